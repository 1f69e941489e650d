//! `capsule demo` end to end (the README's run command), on random-weights bundles so that it
//! runs before any model is trained: the cluster starts, the session streams, every output is
//! written and readable; and `capsule stream` against a cluster that is not there fails clearly.
#![allow(clippy::unwrap_used)]

use std::path::PathBuf;

use assert_cmd::Command;
use capsule_record::{SessionEvent, SessionReader};

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("capsule-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn demo_runs_the_whole_chain_and_writes_its_outputs() {
    let out = scratch("demo");
    let run = Command::cargo_bin("capsule")
        .unwrap()
        .args(["demo", "--random-weights", "--fast", "--seconds", "2", "--trajectory", "6", "--threads", "2", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "stdout:\n{stdout}\nstderr:\n{stderr}");
    for row in [
        "| served default: classical VO + magnetic EKF | ekf-vo |",
        "| magnetic Kalman filter | magnetic-kalman |",
        "| fused network |",
        "| EKF: fits + fused network's motion |",
        "| magnetic only (latest fit) |",
        "| DVO (vision only) |",
        "p99",
    ] {
        assert!(stdout.contains(row), "the table has {row:?}:\n{stdout}");
    }
    for file in ["session.mcap", "trajectories.png", "summary.json", "groundtruth.tum", "fused.tum", "magnetic.tum"] {
        assert!(out.join(file).is_file(), "{file} was not written");
    }
    // The session file holds the inputs, the ground truth and the fused estimates.
    let mut estimates = 0;
    let mut frames = 0;
    for event in SessionReader::open(&out.join("session.mcap")).unwrap() {
        match event.unwrap() {
            SessionEvent::Estimate(_) => estimates += 1,
            SessionEvent::Frame(_) => frames += 1,
            _ => {}
        }
    }
    assert_eq!(frames, 60);
    assert!(estimates >= 2, "{estimates} estimates recorded");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["frames"], 60);
    let results = summary["results"].as_array().unwrap();
    let magnetic = results.iter().find(|r| r["estimate"] == "magnetic only (latest fit)").unwrap();
    assert!(magnetic["ate_translation_mm"].as_f64().unwrap() < 10.0, "magnetic-only works: {summary}");
    // The filters weigh every fit: below 10 mm even with random-weights networks.
    for r in results.iter().filter(|r| r["model_version"].as_str().is_some_and(|v| !v.starts_with("dvo-"))) {
        if r["estimate"] != "fused network" {
            assert!(r["ate_translation_mm"].as_f64().unwrap() < 10.0, "{r}");
        }
    }
    let png = image::open(out.join("trajectories.png")).unwrap();
    assert!(png.width() > 0);
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn stream_to_a_missing_server_fails_with_a_clear_message() {
    let dir = scratch("stream");
    let session = dir.join("s.mcap");
    let sim = Command::cargo_bin("capsule")
        .unwrap()
        .args(["simulate", "--seconds", "0.2", "--out"])
        .arg(&session)
        .output()
        .unwrap();
    assert!(sim.status.success());
    // Port 9 (discard) on loopback: nothing listens there.
    let run = Command::cargo_bin("capsule")
        .unwrap()
        .args(["stream", "--server", "http://127.0.0.1:9"])
        .arg(&session)
        .output()
        .unwrap();
    assert!(!run.status.success());
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(stderr.contains("cannot connect to http://127.0.0.1:9"), "{stderr}");
    std::fs::remove_dir_all(&dir).unwrap();
}
