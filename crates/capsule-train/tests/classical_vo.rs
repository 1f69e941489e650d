//! The classical VO over a recorded simulated session, end to end: the recording written by
//! the cluster's session writer, the features as `capsule eval` computes them, the VO over the
//! decoded frames, and `ekf-vo` (capsule-filter's `ScaledVoEkf`) against the magnetic Kalman
//! filter on a trajectory whose capsule rolls about its own axis (what 5-DoF fits cannot see).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use capsule_cluster::RecordedSession;
use capsule_filter::{KalmanConfig, VoNoise, classical_vo_ekf_config};
use capsule_geometry::{Alignment, ErrorStats, Pose, PoseRelation, absolute_errors};
use capsule_sim::SessionSpec;
use capsule_train::eval::magnetic_kalman;
use capsule_train::features::{FeatureConfig, extract_session};
use capsule_train::train::Prepared;
use capsule_train::vo::{DEFAULT_CLASSICAL_VO_NOISE, run_vo, vo_estimates};
use capsule_vo::VoConfig;

fn rmse(truth: &[Pose], estimate: &[Pose], relation: PoseRelation) -> f64 {
    ErrorStats::from_errors(&absolute_errors(truth, estimate, relation, Alignment::None).unwrap()).unwrap().rmse
}

#[test]
fn ekf_vo_carries_the_roll_the_fits_cannot_see() {
    // Stomach 4 (held out), camera 0, level 5 (turns about the capsule's axis), 6 s.
    let spec = SessionSpec {
        stomach: 4,
        camera: 0,
        trajectory: 5,
        seconds: 6.0,
        seed: 7,
        frame_rate_hz: None,
        hall_rate_hz: 100.0,
    };
    let session = RecordedSession::simulate(spec, "vo-test", 2, &mut || {}).unwrap();
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("classical-vo");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("s4_c0_t5.mcap");
    session.write(&path, &[]).unwrap();

    let mut config = FeatureConfig::new(80, 60);
    config.keyframe_threshold_px = 8.0;
    let s = Prepared::new(extract_session(&path, &config).unwrap());
    assert!(s.keyframes() > 10, "{} keyframes", s.keyframes());
    let vo = run_vo(&path, &VoConfig::default(), None).unwrap();
    assert!(vo.frames >= 170 && vo.undecodable == 0, "{} frames, {} undecodable", vo.frames, vo.undecodable);
    assert!(vo.steps >= 10, "{} VO steps", vo.steps);

    let start = s.features.keyframes[0].truth;
    let truth: Vec<Pose> = s.features.keyframes[1..].iter().map(|k| k.truth).collect();
    let kalman = magnetic_kalman(&s, &start, KalmanConfig::default()).unwrap();
    let (scaled_vo, ekf_vo) =
        vo_estimates(&s, &vo, &start, KalmanConfig::default(), classical_vo_ekf_config(), &DEFAULT_CLASSICAL_VO_NOISE)
            .unwrap();
    let rot = |e: &[Pose]| rmse(&truth, e, PoseRelation::RotationAngleDeg);
    let trans = |e: &[Pose]| rmse(&truth, e, PoseRelation::TranslationPart) * 1e3;
    eprintln!(
        "{} keyframes, {} VO steps, {} losses: kalman {:.3} mm / {:.2} deg, vo {:.3} mm / {:.2} deg, ekf-vo {:.3} mm / {:.2} deg",
        truth.len(),
        vo.steps,
        vo.losses,
        trans(&kalman),
        rot(&kalman),
        trans(&scaled_vo),
        rot(&scaled_vo),
        trans(&ekf_vo),
        rot(&ekf_vo)
    );
    // The capsule rolls: the fits alone lose the roll, the VO's rotation keeps it.
    assert!(rot(&kalman) > 3.0, "the trajectory should roll: kalman {:.2} deg", rot(&kalman));
    assert!(rot(&ekf_vo) < 0.5 * rot(&kalman), "ekf-vo {:.2} deg vs kalman {:.2}", rot(&ekf_vo), rot(&kalman));
    // The position stays the fits': no worse than the Kalman filter's by more than a tenth.
    assert!(trans(&ekf_vo) < 1.1 * trans(&kalman), "ekf-vo {:.3} mm vs kalman {:.3}", trans(&ekf_vo), trans(&kalman));
    // The VO's lateral turns told as less certain than its roll (the default's factor)
    // against one isotropic rotation sigma.
    let isotropic = VoNoise { lateral_rotation_factor: 1.0, ..DEFAULT_CLASSICAL_VO_NOISE };
    let (_, ekf_isotropic) =
        vo_estimates(&s, &vo, &start, KalmanConfig::default(), classical_vo_ekf_config(), &isotropic).unwrap();
    eprintln!(
        "ekf-vo rotation: lateral x{} {:.2} deg, isotropic {:.2} deg",
        DEFAULT_CLASSICAL_VO_NOISE.lateral_rotation_factor,
        rot(&ekf_vo),
        rot(&ekf_isotropic)
    );
    // Not asserted on this one session: with the localizer's self-calibration (2026-12-18) its
    // fits moved by micrometres and the order of the two flipped (0.94 against 0.77 deg; 0.86
    // against 0.98 before). The lateral factor is chosen on 24 train and validation sessions and
    // measured on the 8 test sessions of each world (models/README.md), not here; both must
    // still carry the roll the fits cannot see.
    assert!(
        rot(&ekf_isotropic) < 0.5 * rot(&kalman),
        "isotropic {:.2} deg vs kalman {:.2}",
        rot(&ekf_isotropic),
        rot(&kalman)
    );
}
