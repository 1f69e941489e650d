//! A stored session in formats other systems read: TUM and CSV trajectories, and an HL7 FHIR R4
//! Bundle for the patient record.
//!
//! The FHIR Bundle (type `collection`) holds three resources linked by `urn:uuid:` full URLs:
//! - a **Procedure** for the capsule examination (status from the session's, the procedure
//!   identifier the client supplied, the performed period, the subject a Patient *by
//!   identifier*: the hospital's system has the Patient, the cluster only its identifier);
//! - an **Observation** with the session's summary figures as components (path length in mm,
//!   duration in s, keyframe estimates, the share of fused estimates, and, when the model
//!   had a filter, the mean and largest position uncertainty in mm), part of the Procedure;
//! - a **DocumentReference** carrying the trajectory as a TUM attachment (base64), related to
//!   the Procedure.
//!
//! No clinical code system is claimed: the codes are this system's own (`urn:capsule:*`) with
//! their text, since no standard code names "capsule localization trajectory".

use std::fmt::Write as _;

use serde_json::{Value, json};

use crate::{Estimate, SessionInfo, Source, Status};

/// The identifier system patient ids are sent under, unless configured.
pub const DEFAULT_PATIENT_SYSTEM: &str = "urn:capsule:patient-id";
/// The identifier system procedure ids are sent under, unless configured.
pub const DEFAULT_PROCEDURE_SYSTEM: &str = "urn:capsule:procedure-id";

/// The trajectory in TUM format (`t x y z qx qy qz qw`, seconds and metres), one line per
/// estimate, as `capsule traj` and evo read it.
pub fn tum(estimates: &[Estimate]) -> String {
    let mut s = String::with_capacity(estimates.len() * 96);
    for e in estimates {
        let [x, y, z] = e.position;
        let [w, qx, qy, qz] = e.orientation;
        let _ = writeln!(s, "{:.9} {x:.9} {y:.9} {z:.9} {qx:.9} {qy:.9} {qz:.9} {w:.9}", e.timestamp_ns as f64 * 1e-9);
    }
    s
}

/// The trajectory as CSV with a header row: every stored field of every estimate, the
/// covariance as per-axis standard deviations (position along the world axes, m; rotation about
/// the camera's axes, rad; empty where the model has none, rotation also empty for a
/// position-only filter).
pub fn csv(estimates: &[Estimate]) -> String {
    let mut s = String::from(
        "sequence,timestamp_ns,source,keyframe,x_m,y_m,z_m,qw,qx,qy,qz,magnet_x_m,magnet_y_m,magnet_z_m,latency_ns,\
         sigma_x_m,sigma_y_m,sigma_z_m,sigma_rx_rad,sigma_ry_rad,sigma_rz_rad\n",
    );
    for e in estimates {
        let [x, y, z] = e.position;
        let [w, qx, qy, qz] = e.orientation;
        let (mx, my, mz) = match e.magnetic_position {
            Some([a, b, c]) => (format!("{a:.9}"), format!("{b:.9}"), format!("{c:.9}")),
            None => Default::default(),
        };
        let latency = e.latency_ns.map(|l| l.to_string()).unwrap_or_default();
        let three = |v: Option<[f64; 3]>| v.map_or_else(|| ",,".to_string(), |[a, b, c]| format!("{a:e},{b:e},{c:e}"));
        let position_sigma = three(e.covariance.as_ref().map(|c| c.position_sigmas()));
        let rotation_sigma = three(e.covariance.as_ref().and_then(|c| c.rotation_sigmas()));
        let _ = writeln!(
            s,
            "{},{},{},{},{x:.9},{y:.9},{z:.9},{w:.9},{qx:.9},{qy:.9},{qz:.9},{mx},{my},{mz},{latency},{position_sigma},{rotation_sigma}",
            e.sequence,
            e.timestamp_ns,
            e.source.name(),
            u8::from(e.keyframe)
        );
    }
    s
}

/// Summary figures of a trajectory.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Summary {
    /// Length of the path through the estimates' positions, metres.
    pub path_length_m: f64,
    /// Last estimate's time minus the first's, seconds.
    pub duration_s: f64,
    /// Keyframe estimates.
    pub keyframes: usize,
    /// Share of the keyframe estimates whose source is `fused`.
    pub fused_share: f64,
    /// Mean and largest of the keyframe estimates' RMS position sigma (`sqrt(trace / 3)` of
    /// the position covariance), metres, over those that carry a covariance; `None` when none
    /// does (a network without a filter, or rows from before covariances were stored).
    pub position_sigma_m: Option<(f64, f64)>,
}

/// The summary of `estimates`.
pub fn summary(estimates: &[Estimate]) -> Summary {
    let path_length_m = estimates
        .windows(2)
        .map(|w| {
            let d: f64 = (0..3).map(|i| (w[1].position[i] - w[0].position[i]).powi(2)).sum();
            d.sqrt()
        })
        .sum();
    let duration_s = match (estimates.first(), estimates.last()) {
        (Some(a), Some(b)) => (b.timestamp_ns - a.timestamp_ns) as f64 * 1e-9,
        _ => 0.0,
    };
    let keyframes = estimates.iter().filter(|e| e.keyframe).count();
    let fused = estimates.iter().filter(|e| e.keyframe && e.source == Source::Fused).count();
    let sigmas: Vec<f64> = estimates
        .iter()
        .filter(|e| e.keyframe)
        .filter_map(|e| e.covariance.as_ref())
        .map(crate::Covariance::mean_position_sigma)
        .filter(|s| s.is_finite())
        .collect();
    let position_sigma_m = (!sigmas.is_empty())
        .then(|| (sigmas.iter().sum::<f64>() / sigmas.len() as f64, sigmas.iter().fold(0.0f64, |m, &s| m.max(s))));
    Summary {
        path_length_m,
        duration_s,
        keyframes,
        fused_share: if keyframes == 0 { 0.0 } else { fused as f64 / keyframes as f64 },
        position_sigma_m,
    }
}

/// Where the bundle's identifiers come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FhirSystems {
    /// The identifier system of the patient ids the clients send.
    pub patient: String,
    /// The identifier system of the procedure ids.
    pub procedure: String,
}

impl Default for FhirSystems {
    fn default() -> Self {
        Self { patient: DEFAULT_PATIENT_SYSTEM.into(), procedure: DEFAULT_PROCEDURE_SYSTEM.into() }
    }
}

/// The session as an HL7 FHIR R4 Bundle (JSON).
pub fn fhir_bundle(session: &SessionInfo, estimates: &[Estimate], systems: &FhirSystems) -> Value {
    let procedure_url = format!("urn:uuid:{}", uuid_for(&session.uid, "Procedure"));
    let observation_url = format!("urn:uuid:{}", uuid_for(&session.uid, "Observation"));
    let document_url = format!("urn:uuid:{}", uuid_for(&session.uid, "DocumentReference"));
    let subject = session
        .patient_id
        .as_ref()
        .map(|p| json!({ "identifier": { "system": systems.patient, "value": p }, "type": "Patient" }));
    let start = iso8601(session.started_ns);
    let end = session.ended_ns.map(iso8601);
    let mut period = json!({ "start": start });
    if let Some(end) = &end {
        period["end"] = json!(end);
    }
    let own_code = |code: &str, text: &str| json!({ "coding": [{ "system": "urn:capsule:codes", "code": code, "display": text }], "text": text });

    let mut procedure = json!({
        "resourceType": "Procedure",
        "status": match session.status {
            Status::Running => "in-progress",
            Status::Completed => "completed",
            Status::Cancelled | Status::Failed | Status::Interrupted => "stopped",
        },
        "code": own_code("capsule-localization", "Magnetically guided capsule endoscopy with localization"),
        "performedPeriod": period,
        "note": [{ "text": format!(
            "Localized by model {} (session {}, store uid {}){}",
            session.model_version,
            session.session_id,
            session.uid,
            session.status_message.as_deref().map(|m| format!("; ended: {m}")).unwrap_or_default()
        ) }],
    });
    if let Some(p) = &session.procedure_id {
        procedure["identifier"] = json!([{ "system": systems.procedure, "value": p }]);
    }
    // Procedure.subject is required (1..1): without a patient identifier, the reference says so.
    procedure["subject"] =
        subject.clone().unwrap_or_else(|| json!({ "display": "patient not identified by the client" }));

    let s = summary(estimates);
    let quantity = |code: &str, text: &str, value: f64, unit: &str, ucum: &str| {
        json!({
            "code": own_code(code, text),
            "valueQuantity": { "value": round6(value), "unit": unit, "system": "http://unitsofmeasure.org", "code": ucum },
        })
    };
    let mut observation = json!({
        "resourceType": "Observation",
        "status": if session.status == Status::Running { "preliminary" } else { "final" },
        "code": own_code("capsule-trajectory-summary", "Capsule trajectory summary"),
        "partOf": [{ "reference": procedure_url }],
        "effectivePeriod": procedure["performedPeriod"].clone(),
        "component": [
            quantity("path-length", "Path length", s.path_length_m * 1e3, "mm", "mm"),
            quantity("duration", "Duration", s.duration_s, "s", "s"),
            quantity("keyframes", "Keyframe estimates", s.keyframes as f64, "{estimates}", "{estimates}"),
            quantity("fused-share", "Share of fused estimates", s.fused_share * 100.0, "%", "%"),
        ],
    });
    if let Some((mean, max)) = s.position_sigma_m
        && let Some(components) = observation["component"].as_array_mut()
    {
        // The filters' own uncertainty (1 sigma, RMS over the three axes), where they have one.
        components.push(quantity(
            "position-sigma-mean",
            "Mean position uncertainty (1 sigma, RMS of the axes)",
            mean * 1e3,
            "mm",
            "mm",
        ));
        components.push(quantity(
            "position-sigma-max",
            "Largest position uncertainty (1 sigma, RMS of the axes)",
            max * 1e3,
            "mm",
            "mm",
        ));
    }
    if let Some(subject) = &subject {
        observation["subject"] = subject.clone();
    }

    use base64::Engine as _;
    let tum_text = tum(estimates);
    let mut document = json!({
        "resourceType": "DocumentReference",
        "status": "current",
        "type": own_code("capsule-trajectory", "Capsule trajectory (TUM: t x y z qx qy qz qw; s, m)"),
        "date": end.clone().unwrap_or_else(|| start.clone()),
        "description": format!("Trajectory of capsule session {} ({} estimates)", session.session_id, estimates.len()),
        "content": [{ "attachment": {
            "contentType": "text/plain",
            "data": base64::engine::general_purpose::STANDARD.encode(tum_text.as_bytes()),
            "size": tum_text.len(),
            "title": format!("{}.tum", session.session_id),
        } }],
        "context": { "related": [{ "reference": procedure_url }], "period": procedure["performedPeriod"].clone() },
    });
    if let Some(subject) = &subject {
        document["subject"] = subject.clone();
    }

    json!({
        "resourceType": "Bundle",
        "type": "collection",
        "timestamp": iso8601(crate::now_ns()),
        "entry": [
            { "fullUrl": procedure_url, "resource": procedure },
            { "fullUrl": observation_url, "resource": observation },
            { "fullUrl": document_url, "resource": document },
        ],
    })
}

/// The identifier system under which a pushed bundle's resources carry the store's uid, so a
/// push retried after a lost answer creates nothing twice (conditional create).
pub const STORE_UID_SYSTEM: &str = "urn:capsule:store-uid";

/// The session as an HL7 FHIR R4 **transaction** Bundle, to POST to a FHIR server's base URL:
/// the resources of [`fhir_bundle`], each also identified by the store's uid
/// ([`STORE_UID_SYSTEM`]) and created only if none with that identifier exists
/// (`request.ifNoneExist`), so a retried push is idempotent.
pub fn fhir_transaction(session: &SessionInfo, estimates: &[Estimate], systems: &FhirSystems) -> Value {
    let mut bundle = fhir_bundle(session, estimates, systems);
    bundle["type"] = json!("transaction");
    if let Some(entries) = bundle["entry"].as_array_mut() {
        for entry in entries {
            let kind = entry["resource"]["resourceType"].as_str().unwrap_or_default().to_string();
            let own = json!({ "system": STORE_UID_SYSTEM, "value": session.uid });
            match entry["resource"]["identifier"].as_array_mut() {
                Some(ids) => ids.push(own),
                None => entry["resource"]["identifier"] = json!([own]),
            }
            entry["request"] = json!({
                "method": "POST",
                "url": kind,
                "ifNoneExist": format!("identifier={STORE_UID_SYSTEM}|{}", session.uid),
            });
        }
    }
    bundle
}

fn round6(v: f64) -> f64 {
    (v * 1e6).round() / 1e6
}

/// A stable UUID (version 4 layout, variant 1) for a session's resource, so a re-export names
/// the same resources.
fn uuid_for(uid: &str, kind: &str) -> String {
    use sha2::{Digest, Sha256};
    let mut b: [u8; 16] = Sha256::new().chain_update(uid).chain_update(b"/").chain_update(kind).finalize()[..16]
        .try_into()
        .unwrap_or([0; 16]);
    b[6] = (b[6] & 0x0f) | 0x40;
    b[8] = (b[8] & 0x3f) | 0x80;
    let h: String = b.iter().map(|x| format!("{x:02x}")).collect();
    format!("{}-{}-{}-{}-{}", &h[..8], &h[8..12], &h[12..16], &h[16..20], &h[20..])
}

/// `ns` since the Unix epoch as an RFC 3339 UTC time with milliseconds (FHIR's dateTime/instant).
pub fn iso8601(ns: i64) -> String {
    let secs = ns.div_euclid(1_000_000_000);
    let millis = ns.rem_euclid(1_000_000_000) / 1_000_000;
    let days = secs.div_euclid(86_400);
    let rem = secs.rem_euclid(86_400);
    // Civil date from days since 1970-01-01 (proleptic Gregorian).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}.{millis:03}Z", rem / 3600, (rem % 3600) / 60, rem % 60)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iso8601_matches_known_instants() {
        assert_eq!(iso8601(0), "1970-01-01T00:00:00.000Z");
        // 2026-12-17T21:01:32.250Z
        assert_eq!(iso8601(1_797_541_292_250_000_000), "2026-12-17T21:01:32.250Z");
        // A leap day.
        assert_eq!(iso8601(951_782_400_000_000_000), "2000-02-29T00:00:00.000Z");
    }

    #[test]
    fn uuids_are_stable_and_shaped() {
        let a = uuid_for("abc", "Procedure");
        assert_eq!(a, uuid_for("abc", "Procedure"));
        assert_ne!(a, uuid_for("abc", "Observation"));
        assert_eq!(a.len(), 36);
        assert_eq!(&a[14..15], "4");
        assert!(matches!(&a[19..20], "8" | "9" | "a" | "b"));
    }
}
