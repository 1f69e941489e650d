//! Training: configuration, normalisation and beta from the training split, truncated
//! back-propagation over lanes of keyframes, Adam, validation and early stopping.
//!
//! **Lanes.** Each epoch cuts every training session into lanes of `window * lane_windows`
//! core steps, starting at a random offset (so lane boundaries move from epoch to epoch), and
//! shuffles them into batches of `batch_size` lanes. A lane starts at its first keyframe with
//! zero recurrent state and the initial pose the service would use ([`InitialPose`]), and runs
//! window by window: after each window of `window` keyframes the loss is back-propagated, Adam
//! steps, and the state and pose are carried on, detached, to the lane's next window.
//!
//! **Magnetic steps.** Before the core step of keyframe `k`, every magnetic pose with a
//! timestamp in `(t_{k-1}, t_k]` (for the session's first core step: every one at or before
//! `t_1`) steps the magnetic LSTM at the current pose, as the service orders them. The
//! variable number of samples per interval is padded across the batch with a mask.
//!
//! **Loss** (`docs/model.md`): `||x_hat - x|| + beta * min(||q_hat - q||, ||q_hat + q||)` per
//! keyframe, averaged over the window's keyframes.
//!
//! **Validation** runs every validation session statefully from its start, as the service
//! would, after every epoch: mean loss per keyframe, translation ATE (RMSE, metres, no
//! alignment: the poses are absolute) and rotation RMSE (degrees). The epoch with the lowest
//! validation loss is kept; training stops after `patience` epochs without improvement.
//!
//! | module | owns |
//! | --- | --- |
//! | [`config`] | [`TrainConfig`] and its defaults, [`InitialPose`], [`Selection`] |
//! | [`lanes`] | [`Prepared`] sessions, lanes and their step batches, running lanes through the network |
//! | [`loss`] | the loss, [`Metrics`], normalisation and beta from the training split |
//! | [`fit`] | the fitting loop ([`fit()`], [`fit_features`]), validation scoring, progress reports |
//!
//! Publishing the fitted model is `crate::export`'s; [`crate::train()`] does both.

pub mod config;
pub mod fit;
pub mod lanes;
pub mod loss;

pub use config::*;
pub use fit::*;
pub use lanes::*;
pub use loss::*;

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use std::path::PathBuf;

    use capsule_model::Variant;
    use capsule_proto::v1;

    use super::*;
    use crate::TrainError;
    use crate::rng::Rng;

    #[test]
    fn bad_hyperparameters_name_the_field() {
        let ok = TrainConfig::new(Variant::Fusion);
        assert!(ok.validate().is_ok());
        let field = |c: TrainConfig| match c.validate() {
            Err(TrainError::Config { field, .. }) => field,
            other => panic!("{other:?}"),
        };
        assert_eq!(field(TrainConfig { batch_size: 0, ..ok.clone() }), "batch_size");
        assert_eq!(field(TrainConfig { learning_rate: -1.0, ..ok.clone() }), "learning_rate");
        assert_eq!(field(TrainConfig { learning_rate: f64::NAN, ..ok.clone() }), "learning_rate");
        assert_eq!(field(TrainConfig { lr_decay: 1.5, ..ok.clone() }), "lr_decay");
        assert_eq!(field(TrainConfig { window: 0, ..ok.clone() }), "window");
        assert_eq!(field(TrainConfig { dropout: 1.0, ..ok.clone() }), "dropout");
        assert_eq!(field(TrainConfig { patience: 0, ..ok.clone() }), "patience");
        assert_eq!(field(TrainConfig { beta: Some(0.0), ..ok.clone() }), "beta");
        assert_eq!(field(TrainConfig { core_hidden: 0, ..ok.clone() }), "core_hidden");
        assert_eq!(field(TrainConfig { max_epochs: 0, ..ok.clone() }), "max_epochs");
        let req = v1::TrainRequest { dataset_dir: "/x".into(), batch_size: Some(0), ..Default::default() };
        assert!(
            matches!(TrainConfig::from_request(&req), Err(TrainError::Config { field, .. }) if field == "batch_size")
        );
        let req = v1::TrainRequest { dataset_dir: "/x".into(), variant: 2, window: Some(4), ..Default::default() };
        let (dir, c) = TrainConfig::from_request(&req).unwrap();
        assert_eq!((dir, c.variant, c.window, c.batch_size), (PathBuf::from("/x"), Variant::Dvo, 4, 64));
        let req = v1::TrainRequest { dataset_dir: "/x".into(), variant: 9, ..Default::default() };
        assert!(matches!(TrainConfig::from_request(&req), Err(TrainError::Config { field, .. }) if field == "variant"));
        assert_eq!(c.select_on, Selection::Loss);
        let req = v1::TrainRequest { dataset_dir: "/x".into(), select_on: 2, ..Default::default() };
        assert_eq!(TrainConfig::from_request(&req).unwrap().1.select_on, Selection::Translation);
        let req = v1::TrainRequest { dataset_dir: "/x".into(), select_on: 5, ..Default::default() };
        assert!(
            matches!(TrainConfig::from_request(&req), Err(TrainError::Config { field, .. }) if field == "select_on")
        );
    }

    #[test]
    fn selection_reads_the_figure_it_names() {
        let m = Metrics { validation_loss: 0.5, validation_ate_m: 0.002, validation_rotation_rmse_deg: 3.0 };
        assert_eq!(Selection::Loss.figure(&m), 0.5);
        assert_eq!(Selection::Translation.figure(&m), 0.002);
    }

    #[test]
    fn lanes_cover_every_step_once() {
        let mut rng = Rng::new(3);
        // Fake sessions only need their keyframe counts here.
        let counts = [2usize, 9, 40];
        for len in [1, 3, 8] {
            let mut covered: Vec<Vec<u32>> = counts.iter().map(|&k| vec![0; k]).collect();
            let sessions: Vec<Prepared> = counts.iter().map(|&k| fake(k)).collect();
            for l in make_lanes(&sessions, len, &mut rng) {
                assert!(l.steps() >= 1 && l.steps() <= len, "{l:?}");
                for c in &mut covered[l.session][l.start + 1..=l.last] {
                    *c += 1;
                }
            }
            for (c, &k) in covered.iter().zip(&counts) {
                assert_eq!(c[0], 0);
                assert!(c[1..k].iter().all(|&n| n == 1), "{c:?}");
            }
        }
    }

    fn fake(keyframes: usize) -> Prepared {
        Prepared {
            features: crate::synthetic::session("fake", keyframes, 4, 3, 1),
            truth: vec![[0.0; 7]; keyframes],
            magnetic: vec![],
            mag_range: vec![(0, 0); keyframes],
            camera: vec![],
            anchor: vec![[0.0; 4]; keyframes],
        }
    }
}
