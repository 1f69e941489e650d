//! The fusion protocol's own checks of a session's `start` (session id, camera, what a
//! magnetic stream needs). The conversions it uses (poses, magnetic poses through the hand-eye
//! calibration, quantized flows into the network's planar input) are `capsule_wire`'s.
//! Errors are sentences naming the offending field.

use capsule_geometry::Pose;
use capsule_proto::v1;
use capsule_wire::geometry::checked_pose;

/// Longest session id, characters.
pub const MAX_SESSION_ID_LEN: usize = 128;
/// Largest camera side accepted, pixels.
pub const MAX_CAMERA_SIDE: u32 = 8192;
/// Longest `model_version` and `camera.name`, bytes. (The sensor layout and coils are bounded
/// by the magnetic localizer, which refuses them naming the field and the limit:
/// `capsule_magnetics::track::MAX_SENSORS` and its neighbours.)
pub const MAX_NAME_BYTES: usize = 128;

fn short_name(field: &str, value: &str) -> Result<(), String> {
    if value.len() > MAX_NAME_BYTES {
        return Err(format!("{field} is {} bytes long; the limit is {MAX_NAME_BYTES}", value.len()));
    }
    Ok(())
}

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
    /// The patient and procedure identifiers the client supplied (stored, never logged).
    pub patient_id: Option<String>,
    pub procedure_id: Option<String>,
}

/// Longest patient or procedure identifier.
pub const MAX_CLINICAL_ID_LEN: usize = 64;

/// Checks a patient or procedure identifier: empty (none), or 1-64 printable ASCII characters.
/// The message never repeats the value (it is patient data).
pub fn check_clinical_id(what: &str, id: &str) -> Result<Option<String>, String> {
    if id.is_empty() {
        return Ok(None);
    }
    if id.len() > MAX_CLINICAL_ID_LEN || !id.bytes().all(|b| b.is_ascii_graphic() || b == b' ') {
        return Err(format!(
            "{what} must be 1-{MAX_CLINICAL_ID_LEN} printable ASCII characters (got {} bytes{})",
            id.len(),
            if id.bytes().all(|b| b.is_ascii_graphic() || b == b' ') { "" } else { ", some not printable ASCII" }
        ));
    }
    Ok(Some(id.to_string()))
}

fn finite(values: &[f64]) -> bool {
    values.iter().all(|v| v.is_finite())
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
    short_name("camera.name", &c.name)?;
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
    short_name("model_version", &start.model_version)?;
    let patient_id = check_clinical_id("patient_id", &start.patient_id)?;
    let procedure_id = check_clinical_id("procedure_id", &start.procedure_id)?;
    let camera = start.camera.as_ref().ok_or("start has no camera description")?;
    check_camera(camera)?;
    let initial_pose = start.initial_pose.as_ref().map(|p| checked_pose(p, "initial_pose")).transpose()?;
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
            let hand_eye = checked_pose(hand_eye, "camera.camera_from_magnet")?;
            let track = v1::TrackStart {
                layout: Some(layout.clone()),
                coils: start.coil_layout.clone(),
                magnet: Some(magnet),
                options: None,
                resume_state: Vec::new(),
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
        patient_id,
        procedure_id,
    })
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
    fn names_are_bounded() {
        let camera = v1::CameraDescription {
            name: "c".repeat(129),
            width: 160,
            height: 120,
            fx_px: 100.0,
            fy_px: 100.0,
            ..Default::default()
        };
        let pose = v1::Pose {
            position_m: Some(v1::Vector3::default()),
            orientation: Some(v1::Quaternion { w: 1.0, ..Default::default() }),
            ..Default::default()
        };
        let start = v1::SessionStart {
            session_id: "s".into(),
            camera: Some(camera.clone()),
            initial_pose: Some(pose),
            ..Default::default()
        };
        assert_eq!(setup_from_start(&start).unwrap_err(), "camera.name is 129 bytes long; the limit is 128");
        let named = v1::CameraDescription { name: "c".repeat(128), ..camera };
        let start = v1::SessionStart { camera: Some(named), ..start };
        assert!(setup_from_start(&start).is_ok());
        let start = v1::SessionStart { model_version: "m".repeat(5000), ..start };
        assert_eq!(setup_from_start(&start).unwrap_err(), "model_version is 5000 bytes long; the limit is 128");
    }
}
