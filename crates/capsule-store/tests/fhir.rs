//! The FHIR R4 export against HL7's JSON schema (vendored in tests/data/fhir-r4), and the TUM
//! export read back.
#![allow(clippy::unwrap_used)]

use capsule_store::export::{FhirSystems, STORE_UID_SYSTEM, fhir_bundle, fhir_transaction, summary, tum};
use capsule_store::{Covariance, Estimate, SessionInfo, Source, Status};
use serde_json::Value;

fn validator() -> jsonschema::Validator {
    let text =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/fhir-r4/fhir.schema.json")).unwrap();
    let mut schema: Value = serde_json::from_str(&text).unwrap();
    // Medplum's copy adds its own resource types, 17 of which name two definitions the file
    // lacks (see tests/data/fhir-r4/README.md); they are given here so the schema compiles.
    // The standard resources the export uses do not refer to them.
    let definitions = schema["definitions"].as_object_mut().unwrap();
    assert!(!definitions.contains_key("Resource") && !definitions.contains_key("integer64"));
    definitions.insert("Resource".into(), serde_json::json!({ "$ref": "#/definitions/ResourceList" }));
    definitions.insert("integer64".into(), serde_json::json!({ "type": "string", "pattern": "^[-]?\\d+$" }));
    jsonschema::draft6::new(&schema).unwrap()
}

fn errors(v: &jsonschema::Validator, instance: &Value) -> Vec<String> {
    v.iter_errors(instance).map(|e| format!("{} at {}", e, e.instance_path())).collect()
}

fn session(status: Status, patient: Option<&str>, ended: Option<i64>) -> SessionInfo {
    SessionInfo {
        uid: "0123456789abcdef0123456789abcdef".into(),
        session_id: "ward-7-run".into(),
        patient_id: patient.map(str::to_string),
        procedure_id: Some("EX-2026-9".into()),
        identity: None,
        model_version: "ekf-vo".into(),
        camera: "320x240".into(),
        started_ns: 1_797_541_292_250_000_000,
        ended_ns: ended,
        status,
        status_message: (status == Status::Failed).then(|| "preprocess went away".into()),
        recording: None,
        replica: "r".into(),
        keyframes: 3,
    }
}

fn estimates() -> Vec<Estimate> {
    (0..5)
        .map(|i| Estimate {
            sequence: i * 3,
            timestamp_ns: i * 100_000_000,
            source: if i == 0 { Source::Initial } else { Source::Fused },
            position: [0.001 * i as f64, 0.0, 0.06],
            orientation: [0.0, 1.0, 0.0, 0.0],
            keyframe: true,
            magnetic_position: None,
            latency_ns: None,
            // Position sigmas of 1 mm per axis on odd keyframes, 2 mm on even ones (i > 0).
            covariance: (i > 0).then(|| {
                let v = if i % 2 == 1 { 1e-6 } else { 4e-6 };
                Covariance { position: [v, 0.0, 0.0, 0.0, v, 0.0, 0.0, 0.0, v], pose: None }
            }),
        })
        .collect()
}

fn component<'a>(bundle: &'a Value, code: &str) -> Option<&'a Value> {
    bundle["entry"][1]["resource"]["component"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["code"]["coding"][0]["code"] == code)
}

#[test]
fn every_exported_bundle_is_valid_fhir_r4() {
    let v = validator();
    let cases = [
        session(Status::Completed, Some("MRN-000123"), Some(1_797_541_302_250_000_000)),
        session(Status::Running, Some("MRN-000123"), None),
        session(Status::Failed, None, Some(1_797_541_302_250_000_000)),
        session(Status::Cancelled, Some("x"), Some(1_797_541_292_250_000_001)),
        session(Status::Interrupted, Some("x"), Some(1_797_541_292_250_000_001)),
    ];
    let without_covariance: Vec<Estimate> =
        estimates().into_iter().map(|e| Estimate { covariance: None, ..e }).collect();
    for s in &cases {
        for traj in [estimates(), without_covariance.clone(), Vec::new()] {
            let bundle = fhir_bundle(s, &traj, &FhirSystems::default());
            let e = errors(&v, &bundle);
            assert!(e.is_empty(), "{:?} with {} estimates:\n{}", s.status, traj.len(), e.join("\n"));
            let transaction = fhir_transaction(s, &traj, &FhirSystems::default());
            let e = errors(&v, &transaction);
            assert!(e.is_empty(), "transaction, {:?} with {} estimates:\n{}", s.status, traj.len(), e.join("\n"));
        }
    }
    // The check bites: a Procedure without its required subject (the schema cannot require a
    // primitive such as `status`, which FHIR JSON may carry as `_status`), a bad date, an
    // unknown element.
    let mut broken = fhir_bundle(&cases[0], &estimates(), &FhirSystems::default());
    broken["entry"][0]["resource"].as_object_mut().unwrap().remove("subject");
    assert!(!errors(&v, &broken).is_empty(), "a Procedure without subject is refused");
    let mut broken = fhir_bundle(&cases[0], &estimates(), &FhirSystems::default());
    broken["entry"][1]["resource"]["valueOfTheDay"] = 3.into();
    assert!(!errors(&v, &broken).is_empty(), "an element FHIR does not define is refused");
    let mut broken = fhir_bundle(&cases[0], &estimates(), &FhirSystems::default());
    broken["entry"][0]["resource"]["performedPeriod"]["start"] = "17/12/2026".into();
    assert!(!errors(&v, &broken).is_empty(), "a dateTime in another format is refused");
}

#[test]
fn the_bundle_links_its_resources_and_carries_the_trajectory() {
    use base64::Engine as _;
    let s = session(Status::Completed, Some("MRN-000123"), Some(1_797_541_302_250_000_000));
    let traj = estimates();
    let systems = FhirSystems { patient: "urn:oid:1.2.3".into(), procedure: "urn:oid:4.5.6".into() };
    let b = fhir_bundle(&s, &traj, &systems);
    let entries = b["entry"].as_array().unwrap();
    let procedure_url = entries[0]["fullUrl"].as_str().unwrap();
    assert_eq!(entries[0]["resource"]["subject"]["identifier"]["system"], "urn:oid:1.2.3");
    assert_eq!(entries[0]["resource"]["identifier"][0]["system"], "urn:oid:4.5.6");
    assert_eq!(entries[0]["resource"]["performedPeriod"]["start"], "2026-12-17T21:01:32.250Z");
    assert_eq!(entries[1]["resource"]["partOf"][0]["reference"], procedure_url);
    assert_eq!(entries[2]["resource"]["context"]["related"][0]["reference"], procedure_url);
    let path = &entries[1]["resource"]["component"][0]["valueQuantity"];
    assert_eq!(path["unit"], "mm");
    assert!((path["value"].as_f64().unwrap() - 4.0).abs() < 1e-6, "{path}");
    let data = entries[2]["resource"]["content"][0]["attachment"]["data"].as_str().unwrap();
    let text = String::from_utf8(base64::engine::general_purpose::STANDARD.decode(data).unwrap()).unwrap();
    assert_eq!(text, tum(&traj));
    // A re-export names the same resources.
    assert_eq!(fhir_bundle(&s, &traj, &systems)["entry"][2]["fullUrl"], entries[2]["fullUrl"]);
    let sum = summary(&traj);
    assert_eq!((sum.keyframes, sum.fused_share), (5, 0.8));
}

#[test]
fn the_bundle_reports_the_filters_position_uncertainty_only_when_there_is_one() {
    let s = session(Status::Completed, Some("MRN-000123"), Some(1_797_541_302_250_000_000));
    let b = fhir_bundle(&s, &estimates(), &FhirSystems::default());
    // Sigmas 1, 2, 1, 2 mm on the four keyframes with a covariance: mean 1.5, largest 2.
    let mean = &component(&b, "position-sigma-mean").unwrap()["valueQuantity"];
    assert_eq!(mean["unit"], "mm");
    assert!((mean["value"].as_f64().unwrap() - 1.5).abs() < 1e-6, "{mean}");
    let max = &component(&b, "position-sigma-max").unwrap()["valueQuantity"];
    assert!((max["value"].as_f64().unwrap() - 2.0).abs() < 1e-6, "{max}");
    // A network without a filter (no covariance anywhere): no made-up figure.
    let plain: Vec<Estimate> = estimates().into_iter().map(|e| Estimate { covariance: None, ..e }).collect();
    let b = fhir_bundle(&s, &plain, &FhirSystems::default());
    assert!(component(&b, "position-sigma-mean").is_none() && component(&b, "position-sigma-max").is_none());
    assert!(component(&b, "path-length").is_some());
}

#[test]
fn the_transaction_bundle_creates_each_resource_once_by_the_store_uid() {
    let s = session(Status::Completed, Some("MRN-000123"), Some(1_797_541_302_250_000_000));
    let t = fhir_transaction(&s, &estimates(), &FhirSystems::default());
    assert_eq!(t["type"], "transaction");
    let entries = t["entry"].as_array().unwrap();
    assert_eq!(entries.len(), 3);
    for e in entries {
        let kind = e["resource"]["resourceType"].as_str().unwrap();
        assert_eq!(e["request"]["method"], "POST");
        assert_eq!(e["request"]["url"], kind);
        assert_eq!(e["request"]["ifNoneExist"], format!("identifier={STORE_UID_SYSTEM}|{}", s.uid));
        let ids = e["resource"]["identifier"].as_array().unwrap();
        assert!(ids.iter().any(|i| i["system"] == STORE_UID_SYSTEM && i["value"] == s.uid.as_str()), "{kind}");
    }
    // The Procedure keeps the hospital's procedure identifier first.
    assert_eq!(entries[0]["resource"]["identifier"][0]["value"], "EX-2026-9");
    // The schema checks the requests: a method HTTP does not have is refused.
    let mut broken = t.clone();
    broken["entry"][0]["request"]["method"] = "FETCH".into();
    assert!(!errors(&validator(), &broken).is_empty());
}
