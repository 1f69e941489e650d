//! The magnetic-only baseline: the camera's pose from each magnetic fit alone, through the
//! hand-eye calibration.
//!
//! A 5-DoF fit leaves the roll about the magnet's moment unobservable. The baseline resolves
//! it by continuity: of all camera orientations consistent with the fitted axis, it takes the
//! one closest to its previous estimate (starting from the session's initial pose), which is
//! what a tracker without vision can do.

use capsule_geometry::Pose;
use capsule_proto::v1;

/// The camera poses (camera -> world) of the fits with status OK, by timestamp, ns.
///
/// `camera_from_magnet` is the hand-eye calibration (magnet -> camera); `initial` seeds the
/// roll (the identity when absent). Each fit goes through
/// [`capsule_geometry::camera_from_fit`] with the previous estimate's orientation.
pub fn camera_track(fits: &[v1::MagneticPose], camera_from_magnet: &Pose, initial: Option<&Pose>) -> Vec<(u64, Pose)> {
    let mut previous = initial.map_or(nalgebra::UnitQuaternion::identity(), |p| p.rotation);
    let mut track = Vec::new();
    for fit in fits {
        let Some((position, axis)) = capsule_wire::magnetics::ok_fit(fit) else { continue };
        let Some(camera) =
            capsule_geometry::camera_from_fit(&position, &axis.into_inner(), camera_from_magnet, Some(&previous))
        else {
            continue;
        };
        previous = camera.rotation;
        track.push((fit.timestamp_ns, camera));
    }
    track
}

/// For each timestamp of `at` (ns, increasing), the latest pose of `track` at or before it.
pub fn latest_at(track: &[(u64, Pose)], at: &[u64]) -> Vec<(u64, Pose)> {
    let mut out = Vec::with_capacity(at.len());
    let mut i = 0;
    let mut latest = None;
    for &t in at {
        while i < track.len() && track[i].0 <= t {
            latest = Some(track[i].1);
            i += 1;
        }
        if let Some(p) = latest {
            out.push((t, p));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    use super::*;

    fn fit(t: u64, magnet: &Pose) -> v1::MagneticPose {
        let p = magnet.translation.vector;
        let a = magnet.rotation * Vector3::z();
        v1::MagneticPose {
            timestamp_ns: t,
            status: v1::FitStatus::Ok as i32,
            position_m: Some(v1::Vector3 { x: p.x, y: p.y, z: p.z }),
            axis: Some(v1::Vector3 { x: a.x, y: a.y, z: a.z }),
            ..Default::default()
        }
    }

    #[test]
    fn recovers_the_camera_pose_up_to_the_roll_it_tracks() {
        let camera_from_magnet = Pose::from_parts(
            Translation3::new(0.001, -0.002, 0.004),
            UnitQuaternion::from_euler_angles(0.1, -0.2, 0.3),
        );
        // A camera turning slowly; its magnet pose follows through the calibration.
        let cameras: Vec<Pose> = (0..50)
            .map(|k| {
                let s = k as f64 * 0.02;
                Pose::from_parts(
                    Translation3::new(0.01 * s, 0.005, 0.06),
                    UnitQuaternion::from_euler_angles(0.3 * s, 0.2, 0.5 * s),
                )
            })
            .collect();
        let fits: Vec<_> = cameras.iter().enumerate().map(|(k, c)| fit(k as u64, &(c * camera_from_magnet))).collect();
        let track = camera_track(&fits, &camera_from_magnet, Some(&cameras[0]));
        assert_eq!(track.len(), cameras.len());
        for ((_, est), truth) in track.iter().zip(&cameras) {
            // What the fit observes is reproduced exactly: the magnet's position and axis.
            let (m_est, m_true) = (est * camera_from_magnet, truth * camera_from_magnet);
            assert!((m_est.translation.vector - m_true.translation.vector).norm() < 1e-12);
            assert!((m_est.rotation * Vector3::z() - m_true.rotation * Vector3::z()).norm() < 1e-9);
        }
        // The first estimate starts from the initial pose's roll: it is the initial pose.
        assert!((cameras[0].inverse() * track[0].1).rotation.angle() < 1e-9);
        // A capsule at rest keeps its roll.
        let still = vec![fits[0].clone(), fits[0].clone(), fits[0].clone()];
        for (_, est) in camera_track(&still, &camera_from_magnet, Some(&cameras[0])) {
            assert!((cameras[0].inverse() * est).rotation.angle() < 1e-9);
            assert!((cameras[0].inverse() * est).translation.vector.norm() < 1e-12);
        }
    }

    #[test]
    fn skips_bad_fits_and_samples_the_latest() {
        let mut bad = fit(5, &Pose::identity());
        bad.status = v1::FitStatus::Diverged as i32;
        let fits = vec![fit(1, &Pose::translation(0.0, 0.0, 0.05)), bad, fit(9, &Pose::translation(0.01, 0.0, 0.05))];
        let track = camera_track(&fits, &Pose::identity(), None);
        assert_eq!(track.iter().map(|t| t.0).collect::<Vec<_>>(), vec![1, 9]);
        let at = latest_at(&track, &[0, 1, 4, 9, 20]);
        assert_eq!(at.iter().map(|t| t.0).collect::<Vec<_>>(), vec![1, 4, 9, 20]);
        assert!((at[1].1.translation.vector.x - 0.0).abs() < 1e-12);
        assert!((at[3].1.translation.vector.x - 0.01).abs() < 1e-12);
    }
}
