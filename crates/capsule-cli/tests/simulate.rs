//! `capsule simulate` / `dataset`: files that read back, byte-identical per seed, clear refusals.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use assert_cmd::Command;
use capsule_record::{SessionEvent, SessionReader};

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("capsule-cli-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn simulate(out: &Path, extra: &[&str]) -> std::process::Output {
    Command::cargo_bin("capsule")
        .unwrap()
        .args(["simulate", "--stomach", "3", "--camera", "2", "--trajectory", "6", "--seconds", "0.5", "--seed", "11"])
        .args(extra)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

#[test]
fn simulated_session_reads_back_and_is_reproducible() {
    let dir = scratch("sim");
    let (a, b) = (dir.join("a").join("s.mcap"), dir.join("b").join("s.mcap"));
    std::fs::create_dir_all(a.parent().unwrap()).unwrap();
    std::fs::create_dir_all(b.parent().unwrap()).unwrap();
    assert!(simulate(&a, &["--threads", "2"]).status.success());
    assert!(simulate(&b, &["--threads", "1"]).status.success());
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap(), "same seed, different bytes");

    let reader = SessionReader::open(&a).unwrap();
    let header = reader.header().clone();
    assert_eq!((header.camera.width, header.camera.height), (640, 480));
    assert_eq!(header.sensor_layout.sensors.len(), 64);
    assert_eq!(header.coil_layout.coils.len(), 4);
    assert!(header.magnet.moment_am2 > 0.1);
    assert_eq!(header.metadata["trajectory"], "6");
    let (mut frames, mut halls, mut truths, mut last) = (0, 0, 0, 0);
    for e in reader {
        let e = e.unwrap();
        let t = match &e {
            SessionEvent::Frame(f) => {
                frames += 1;
                assert!(image::load_from_memory(&f.data).is_ok());
                f.timestamp_ns
            }
            SessionEvent::Hall(h) => {
                halls += 1;
                assert_eq!(h.values_t.len(), 64);
                assert_eq!(h.coil_currents_a.len(), 4);
                h.timestamp_ns
            }
            SessionEvent::CameraTruth { timestamp_ns, .. } => {
                truths += 1;
                *timestamp_ns
            }
            SessionEvent::MagnetTruth { timestamp_ns, .. } => *timestamp_ns,
            SessionEvent::Estimate(_) => panic!("a fresh simulation has no estimates"),
        };
        assert!(t >= last, "events out of order");
        last = t;
    }
    assert_eq!((frames, halls, truths), (15, 50, 65));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_options_name_the_option_and_leave_no_file() {
    let dir = scratch("bad");
    let out = dir.join("x.mcap");
    for (args, want) in
        [(vec!["--seconds", "0"], "--seconds"), (vec!["--hall-rate=-3"], "--hall-rate"), (vec!["--fps", "0"], "--fps")]
    {
        let o = simulate(&out, &args);
        assert!(!o.status.success());
        let err = String::from_utf8(o.stderr).unwrap();
        assert!(err.contains(want), "{args:?}: {err}");
        assert!(!out.exists());
    }
    let o = Command::cargo_bin("capsule")
        .unwrap()
        .args(["simulate", "--stomach", "5", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8(o.stderr).unwrap().contains("--stomach 5: unknown stomach, choose 0-4"));
    assert!(!out.exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn dataset_splits_by_stomach_and_camera() {
    let dir = scratch("dataset");
    let o = Command::cargo_bin("capsule")
        .unwrap()
        .args(["dataset", "--seconds", "0.2", "--stomachs", "5", "--cameras", "4", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap();
    let sessions = manifest["sessions"].as_array().unwrap();
    assert_eq!(sessions.len(), 20);
    let mut levels = std::collections::BTreeSet::new();
    for s in sessions {
        let (stomach, camera) = (s["stomach"].as_u64().unwrap(), s["camera"].as_u64().unwrap());
        let want = if stomach == 4 || camera == 3 {
            "test"
        } else if stomach == 3 {
            "validation"
        } else {
            "train"
        };
        assert_eq!(s["split"], want);
        assert!(dir.join(s["file"].as_str().unwrap()).exists());
        levels.insert(s["trajectory"].as_u64().unwrap());
    }
    assert_eq!(levels.len(), 6, "every trajectory level appears");
    std::fs::remove_dir_all(&dir).unwrap();
}
