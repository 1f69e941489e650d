//! Small synthetic feature sets for tests (here and in the trainer service): a smooth
//! trajectory, flow bins that follow its motion, and magnetic fits through the hand-eye with
//! noise, at any flow size.

use capsule_geometry::{Pose, exp_so3};
use nalgebra::{Translation3, UnitQuaternion, Vector3};

use crate::features::{FitKind, FitUncertainty, Keyframe, MagneticFix, SessionFeatures};
use crate::rng::Rng;

/// Magnetic samples per keyframe interval (10 ms apart, keyframes 50 ms apart) before jitter.
const SAMPLES_PER_KEYFRAME: usize = 5;

/// A session of `keyframes` keyframes with `width x height` flow, 1024 bins over +-800 px.
pub fn session(name: &str, keyframes: usize, width: usize, height: usize, seed: u64) -> SessionFeatures {
    let mut rng = Rng::new(seed);
    let phase = rng.unit() * 6.0;
    let camera_from_magnet = Pose::from_parts(Translation3::new(0.0, 0.0, -0.012), UnitQuaternion::identity());
    let pose_at = |t: f64| {
        let p = Vector3::new(0.01 * (0.7 * t + phase).sin(), 0.008 * (0.5 * t + phase).cos(), 0.07 + 0.004 * t.sin());
        let q = exp_so3(&Vector3::new(0.2 * (0.3 * t).sin(), 0.15 * (0.4 * t + phase).cos(), 0.3 * t));
        Pose::from_parts(Translation3::from(p), q)
    };
    let dt_keyframe = 0.05;
    let bins = 1024u32;
    let mut frames = Vec::with_capacity(keyframes);
    for k in 0..keyframes {
        let t = k as f64 * dt_keyframe;
        let truth = pose_at(t);
        let flow = if k == 0 {
            Vec::new()
        } else {
            // A flow field that moves with the translation and rotation of the step.
            let rel = pose_at(t - dt_keyframe).inverse() * truth;
            let v = rel.translation.vector * 4000.0;
            let w = rel.rotation.scaled_axis() * 300.0;
            let mut f = vec![0u16; 2 * width * height];
            for y in 0..height {
                for x in 0..width {
                    let (u, vv) = (x as f64 / width as f64 - 0.5, y as f64 / height as f64 - 0.5);
                    let fx = v.x + w.y - w.z * vv + u * v.z + rng.unit() - 0.5;
                    let fy = v.y - w.x + w.z * u + vv * v.z + rng.unit() - 0.5;
                    let q = |c: f64| {
                        ((c + 800.0) / 1600.0 * f64::from(bins)).floor().clamp(0.0, f64::from(bins - 1)) as u16
                    };
                    f[y * width + x] = q(fx);
                    f[width * height + y * width + x] = q(fy);
                }
            }
            f
        };
        frames.push(Keyframe { timestamp_ns: (t * 1e9).round() as u64, truth, flow });
    }
    let mut magnetic = Vec::new();
    let total = keyframes.saturating_sub(1) * SAMPLES_PER_KEYFRAME + 1;
    for i in 0..total {
        let t = i as f64 * dt_keyframe / SAMPLES_PER_KEYFRAME as f64 + 0.001 * rng.unit();
        let magnet = pose_at(t) * camera_from_magnet;
        let noise = Vector3::new(rng.unit() - 0.5, rng.unit() - 0.5, rng.unit() - 0.5) * 0.001;
        let p = magnet.translation.vector + noise;
        let a = magnet.rotation * Vector3::z();
        let valid = rng.unit() > 0.1;
        magnetic.push(MagneticFix {
            timestamp_ns: (t * 1e9).round() as u64,
            position: [p.x, p.y, p.z],
            axis: [a.x, a.y, a.z],
            valid,
            status: if valid { FitKind::Ok } else { FitKind::HighResidual },
            uncertainty: Some(uncertainty(&a)),
        });
    }
    magnetic.sort_by_key(|m| m.timestamp_ns);
    SessionFeatures {
        name: name.to_owned(),
        flow_width: width,
        flow_height: height,
        bins,
        range_px: 800.0,
        camera_from_magnet,
        keyframes: frames,
        magnetic,
        rejected_frames: 0,
    }
}

/// The covariance of the synthetic fits: uniform +-0.5 mm noise per axis (sigma 0.29 mm), the
/// axis exact (0.01 rad stated), in a tangent basis of `axis`.
fn uncertainty(axis: &Vector3<f64>) -> FitUncertainty {
    let seed = if axis.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
    let ta = axis.cross(&seed).normalize();
    let tb = axis.cross(&ta).normalize();
    let mut covariance = [0.0; 25];
    for (i, v) in [1e-6 / 12.0, 1e-6 / 12.0, 1e-6 / 12.0, 1e-4, 1e-4].into_iter().enumerate() {
        covariance[i * 6] = v;
    }
    FitUncertainty { covariance, tangent_basis: [[ta.x, ta.y, ta.z], [tb.x, tb.y, tb.z]] }
}
