//! Wire types <-> validated domain types, in one place: the session's `start`, camera poses,
//! magnetic poses through the hand-eye calibration, and quantized flows into the network's
//! planar input. Errors are sentences naming the offending field.

use capsule_geometry::Pose;
use capsule_proto::v1;
use nalgebra::{Quaternion, Translation3, Unit, UnitQuaternion, Vector3};

/// Longest session id, characters.
pub const MAX_SESSION_ID_LEN: usize = 128;
/// Largest camera side accepted, pixels.
pub const MAX_CAMERA_SIDE: u32 = 8192;
/// A quaternion whose norm is within this of 1 is normalized; beyond, it is rejected.
const QUATERNION_NORM_TOLERANCE: f64 = 0.01;

/// A validated `start`.
#[derive(Debug, Clone)]
pub struct SessionSetup {
    /// 1-128 characters from `[A-Za-z0-9._-]`.
    pub session_id: String,
    /// The camera, as sent (validated).
    pub camera: v1::CameraDescription,
    /// Hand-eye calibration, magnet -> camera; `None` when the session has no magnetic stream.
    pub camera_from_magnet: Option<Pose>,
    /// The `Track` start for the magnetic localizer; `None`: no sensor layout, vision only.
    pub track_start: Option<v1::TrackStart>,
    /// Model version asked for (empty: the default).
    pub model_version: String,
    /// The camera's pose at the first keyframe, if the client knows it.
    pub initial_pose: Option<Pose>,
    /// Whether to record the session.
    pub record: bool,
}

fn finite(values: &[f64]) -> bool {
    values.iter().all(|v| v.is_finite())
}

/// A unit quaternion from the wire, normalized when within 1 % of unit length.
pub fn quaternion(q: &v1::Quaternion, what: &str) -> Result<UnitQuaternion<f64>, String> {
    let q = Quaternion::new(q.w, q.x, q.y, q.z);
    let n = q.norm();
    if !n.is_finite() || (n - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
        return Err(format!("{what} is not a unit quaternion (norm {n})"));
    }
    Ok(UnitQuaternion::new_normalize(q))
}

/// A domain pose from a wire pose, naming `what` in errors.
pub fn pose_from_proto(p: &v1::Pose, what: &str) -> Result<Pose, String> {
    let t = p.position_m.as_ref().ok_or_else(|| format!("{what}.position_m is missing"))?;
    if !finite(&[t.x, t.y, t.z]) {
        return Err(format!("{what}.position_m is not finite"));
    }
    let q = p.orientation.as_ref().ok_or_else(|| format!("{what}.orientation is missing"))?;
    let q = quaternion(q, &format!("{what}.orientation"))?;
    Ok(Pose::from_parts(Translation3::new(t.x, t.y, t.z), q))
}

/// A wire pose from a domain pose.
pub fn pose_to_proto(timestamp_ns: u64, pose: &Pose) -> v1::Pose {
    capsule_record::pose_to_proto(timestamp_ns, pose)
}

/// Checks a session id: 1-128 characters from `[A-Za-z0-9._-]` (it names the recording file).
pub fn check_session_id(id: &str) -> Result<(), String> {
    if id.is_empty() || id.len() > MAX_SESSION_ID_LEN {
        return Err(format!(
            "session_id must have 1-{MAX_SESSION_ID_LEN} characters from [A-Za-z0-9._-], got {} characters",
            id.chars().count()
        ));
    }
    if let Some(c) = id.chars().find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'))) {
        return Err(format!("session_id {id:?} contains {c:?}: only [A-Za-z0-9._-] are allowed"));
    }
    if id.chars().all(|c| c == '.') {
        return Err(format!("session_id {id:?} is not a usable file name"));
    }
    Ok(())
}

fn check_camera(c: &v1::CameraDescription) -> Result<(), String> {
    if c.width == 0 || c.height == 0 || c.width > MAX_CAMERA_SIDE || c.height > MAX_CAMERA_SIDE {
        return Err(format!(
            "camera width and height must be in 1..={MAX_CAMERA_SIDE} pixels, got {}x{}",
            c.width, c.height
        ));
    }
    if !(c.fx_px.is_finite() && c.fx_px > 0.0 && c.fy_px.is_finite() && c.fy_px > 0.0) {
        return Err(format!("camera fx_px and fy_px must be positive, got {} and {}", c.fx_px, c.fy_px));
    }
    if !finite(&[c.cx_px, c.cy_px, c.k1, c.k2, c.k3, c.p1, c.p2]) {
        return Err("camera principal point and distortion coefficients must be finite".into());
    }
    if !(c.frame_rate_hz.is_finite() && c.frame_rate_hz >= 0.0) {
        return Err(format!("camera frame_rate_hz must be finite and >= 0, got {}", c.frame_rate_hz));
    }
    Ok(())
}

/// Validates a `start`; errors are sentences naming the field ("invalid start: ...").
pub fn setup_from_start(start: &v1::SessionStart) -> Result<SessionSetup, String> {
    check_session_id(&start.session_id)?;
    let camera = start.camera.as_ref().ok_or("start has no camera description")?;
    check_camera(camera)?;
    let initial_pose = start.initial_pose.as_ref().map(|p| pose_from_proto(p, "initial_pose")).transpose()?;
    let (track_start, camera_from_magnet) = match &start.sensor_layout {
        None => {
            if initial_pose.is_none() {
                return Err("a session without a sensor layout (vision only) needs an initial_pose: without \
                            magnetic fits there is nothing else to start from"
                    .into());
            }
            (None, None)
        }
        Some(layout) => {
            if layout.sensors.is_empty() {
                return Err("sensor_layout has no sensors (leave it out for a vision-only session)".into());
            }
            let magnet = start.magnet.ok_or("start has a sensor layout but no magnet description")?;
            let hand_eye = camera.camera_from_magnet.as_ref().ok_or(
                "camera.camera_from_magnet is missing: the hand-eye calibration is needed to use magnetic poses",
            )?;
            let hand_eye = pose_from_proto(hand_eye, "camera.camera_from_magnet")?;
            let track = v1::TrackStart {
                layout: Some(layout.clone()),
                coils: start.coil_layout.clone(),
                magnet: Some(magnet),
                options: None,
            };
            (Some(track), Some(hand_eye))
        }
    };
    Ok(SessionSetup {
        session_id: start.session_id.clone(),
        camera: camera.clone(),
        camera_from_magnet,
        track_start,
        model_version: start.model_version.clone(),
        initial_pose,
        record: start.record,
    })
}

/// Position and axis of a fitted magnetic pose, if complete and finite.
pub fn magnet_position_axis(m: &v1::MagneticPose) -> Option<(Vector3<f64>, Unit<Vector3<f64>>)> {
    let p = m.position_m.as_ref()?;
    let a = m.axis.as_ref()?;
    if !finite(&[p.x, p.y, p.z, a.x, a.y, a.z]) {
        return None;
    }
    let axis = Unit::try_new(Vector3::new(a.x, a.y, a.z), 1e-9)?;
    Some((Vector3::new(p.x, p.y, p.z), axis))
}

/// The camera pose a magnetic fit implies, through the hand-eye calibration (`camera_from_magnet`,
/// magnet -> camera). The roll about the magnet's axis is unobservable: with `previous` (the
/// previous camera estimate) it is the previous one's (the magnet frame is the previous magnet
/// frame turned by the shortest rotation taking its axis to the fitted axis); without, it is the
/// fit's own convention (the shortest rotation from world +z to the axis: "roll 0").
pub fn camera_from_magnetic(m: &v1::MagneticPose, camera_from_magnet: &Pose, previous: Option<&Pose>) -> Option<Pose> {
    let (position, axis) = magnet_position_axis(m)?;
    let rotation = match previous {
        Some(prev) => {
            let prev_magnet = prev.rotation * camera_from_magnet.rotation;
            let prev_axis = prev_magnet * Vector3::z();
            let turn = UnitQuaternion::rotation_between(&prev_axis, &axis).unwrap_or_else(|| {
                // Opposite axes: a half turn about any axis perpendicular to the previous one.
                let perp = prev_magnet * Vector3::x();
                UnitQuaternion::from_axis_angle(&Unit::new_normalize(perp), std::f64::consts::PI)
            });
            turn * prev_magnet
        }
        None => UnitQuaternion::rotation_between(&Vector3::z(), &axis)
            .unwrap_or_else(|| UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)),
    };
    let magnet = Pose::from_parts(Translation3::from(position), rotation);
    Some(magnet * camera_from_magnet.inverse())
}

/// Why a keyframe's flow cannot feed the network.
pub fn flow_to_planar(
    flow: &v1::QuantizedFlow,
    width: usize,
    height: usize,
    bins: u32,
    range_px: f64,
) -> Result<Vec<f32>, String> {
    if flow.width as usize != width || flow.height as usize != height {
        return Err(format!("flow is {}x{}, the model takes {width}x{height}", flow.width, flow.height));
    }
    if flow.bins != bins {
        return Err(format!("flow has {} bins, the model takes {bins}", flow.bins));
    }
    let n = width * height;
    if flow.values.len() != 2 * n {
        return Err(format!("flow has {} values, {width}x{height} needs {}", flow.values.len(), 2 * n));
    }
    if !(flow.range_px.is_finite() && flow.range_px > 0.0) {
        return Err(format!("flow range_px must be positive, got {}", flow.range_px));
    }
    if let Some(v) = flow.values.iter().find(|v| **v >= bins) {
        return Err(format!("flow bin {v} is out of range (bins {bins})"));
    }
    let mut planar = vec![0.0f32; 2 * n];
    // Same range as the model: bins as they are. Otherwise re-bin each value's displacement
    // (the bin's centre) into the model's range, so a camera of another size still feeds the
    // network displacements in pixels.
    let same = ((flow.range_px - range_px) / range_px).abs() < 1e-9;
    let b = f64::from(bins);
    let rebin = |v: u32| -> f32 {
        if same {
            return v as f32;
        }
        let d = (f64::from(v) + 0.5) * 2.0 * flow.range_px / b - flow.range_px;
        ((d + range_px) / (2.0 * range_px) * b).floor().clamp(0.0, b - 1.0) as f32
    };
    for (i, pair) in flow.values.chunks_exact(2).enumerate() {
        planar[i] = rebin(pair[0]);
        planar[n + i] = rebin(pair[1]);
    }
    Ok(planar)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn session_ids() {
        assert!(check_session_id("run-1_a.b").is_ok());
        assert!(check_session_id("").is_err());
        assert!(check_session_id("a/b").unwrap_err().contains("'/'"));
        assert!(check_session_id("..").is_err());
        assert!(check_session_id(&"x".repeat(129)).is_err());
        assert!(check_session_id(&"x".repeat(128)).is_ok());
    }

    #[test]
    fn flow_is_deinterleaved_and_rebinned() {
        let flow = v1::QuantizedFlow { width: 2, height: 1, bins: 4, values: vec![0, 1, 2, 3], range_px: 8.0 };
        assert_eq!(flow_to_planar(&flow, 2, 1, 4, 8.0).unwrap(), vec![0.0, 2.0, 1.0, 3.0]);
        // Bin centres -6, -2, 2, 6 px in a range of 8; in a range of 16 (bins of 8 px): 0, 1, 2, 3 -> 1, 1, 2, 2.
        assert_eq!(flow_to_planar(&flow, 2, 1, 4, 16.0).unwrap(), vec![1.0, 2.0, 1.0, 2.0]);
        assert!(flow_to_planar(&flow, 3, 1, 4, 8.0).unwrap_err().contains("2x1"));
        assert!(flow_to_planar(&flow, 2, 1, 8, 8.0).unwrap_err().contains("bins"));
        let bad = v1::QuantizedFlow { values: vec![0, 1, 2, 9], ..flow };
        assert!(flow_to_planar(&bad, 2, 1, 4, 8.0).unwrap_err().contains("out of range"));
    }

    #[test]
    fn magnetic_pose_through_hand_eye_keeps_the_previous_roll() {
        // Magnet 12 mm behind the lens, along the camera axis.
        let hand_eye = Pose::from_parts(Translation3::new(0.0, 0.0, -0.012), UnitQuaternion::identity());
        let camera =
            Pose::from_parts(Translation3::new(0.01, -0.02, 0.06), UnitQuaternion::from_euler_angles(0.3, -0.4, 1.2));
        let magnet = camera * hand_eye;
        let axis = magnet.rotation * Vector3::z();
        let m = v1::MagneticPose {
            position_m: Some(v1::Vector3 { x: magnet.translation.x, y: magnet.translation.y, z: magnet.translation.z }),
            axis: Some(v1::Vector3 { x: axis.x, y: axis.y, z: axis.z }),
            status: v1::FitStatus::Ok as i32,
            ..Default::default()
        };
        // With the true previous pose, the roll is recovered exactly.
        let back = camera_from_magnetic(&m, &hand_eye, Some(&camera)).unwrap();
        assert!((back.translation.vector - camera.translation.vector).norm() < 1e-12);
        assert!(back.rotation.angle_to(&camera.rotation) < 1e-9);
        // Without, the position still follows (the offset is along the axis) and the axis agrees.
        let roll0 = camera_from_magnetic(&m, &hand_eye, None).unwrap();
        assert!((roll0.translation.vector - camera.translation.vector).norm() < 1e-12);
        assert!(((roll0.rotation * Vector3::z()) - (camera.rotation * Vector3::z())).norm() < 1e-9);
    }
}
