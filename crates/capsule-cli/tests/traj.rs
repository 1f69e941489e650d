//! `capsule traj` against evo's own output on the golden trajectories, and its errors.
#![allow(clippy::unwrap_used)]

use std::path::PathBuf;

use assert_cmd::Command;
use serde_json::Value;

fn data_dir() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/data/golden/trajectory"))
}

fn capsule_json(args: &[&str]) -> Value {
    let out = Command::cargo_bin("capsule").unwrap().args(args).arg("--json").current_dir(data_dir()).output().unwrap();
    assert!(out.status.success(), "capsule {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Every golden case, every metric evo reported, every statistic, to 1e-6 relative.
#[test]
fn reproduces_evo_goldens() {
    let golden: Value = serde_json::from_str(&std::fs::read_to_string(data_dir().join("evo.json")).unwrap()).unwrap();
    let cases = golden["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 3);
    let mut checked = 0;
    for case in cases {
        let gt = case["groundtruth"].as_str().unwrap();
        let est = case["estimate"].as_str().unwrap();
        let metrics: [(&str, Vec<&str>); 4] = [
            ("ape_translation", vec!["traj", "ape", gt, est, "--relation", "trans"]),
            ("ape_translation_aligned_se3", vec!["traj", "ape", gt, est, "--align", "se3"]),
            ("ape_rotation_angle_deg", vec!["traj", "ape", gt, est, "--relation", "angle_deg"]),
            ("rpe_translation_delta1", vec!["traj", "rpe", gt, est, "--delta", "1"]),
        ];
        for (name, args) in metrics {
            let want = &case["results"][name];
            assert!(want.is_object(), "golden lacks {name}");
            let got = capsule_json(&args);
            for stat in ["rmse", "mean", "median", "std", "min", "max", "sse"] {
                let w = want[stat].as_f64().unwrap();
                let g = got[stat].as_f64().unwrap();
                // The goldens are printed with 9 decimals: allow that rounding too.
                let tol = 1e-6 * w.abs() + 5e-10;
                assert!((g - w).abs() <= tol, "{gt} {name} {stat}: ours {g}, evo {w}");
                checked += 1;
            }
        }
    }
    assert_eq!(checked, 3 * 4 * 7);
}

#[test]
fn sim3_alignment_is_no_worse_than_se3() {
    let se3 = capsule_json(&["traj", "ape", "case1_groundtruth.tum", "case1_estimate.tum", "--align", "se3"]);
    let sim3 = capsule_json(&["traj", "ape", "case1_groundtruth.tum", "case1_estimate.tum", "--align", "sim3"]);
    let (a, b) = (se3["rmse"].as_f64().unwrap(), sim3["rmse"].as_f64().unwrap());
    assert!(b <= a + 1e-12 && b > 0.5 * a, "se3 {a}, sim3 {b}");
}

#[test]
fn malformed_tum_gives_one_line_naming_file_and_line() {
    let dir = std::env::temp_dir().join(format!("capsule-cli-traj-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.tum");
    std::fs::write(&bad, "0 0 0 0 0 0 0 1\n0.05 0 0 0 0 0 1\n").unwrap();
    let gt = data_dir().join("case0_groundtruth.tum");
    let out = Command::cargo_bin("capsule").unwrap().arg("traj").arg("ape").arg(&gt).arg(&bad).output().unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8(out.stderr).unwrap();
    assert_eq!(stderr.lines().count(), 1, "{stderr}");
    assert!(stderr.contains(&format!("{}:2: expected 8 numbers", bad.display())), "{stderr}");
    assert!(!stderr.contains("panicked"));
}

#[test]
fn missing_file_is_an_error_not_a_panic() {
    let out = Command::cargo_bin("capsule").unwrap().args(["traj", "rpe", "nope.tum", "nope2.tum"]).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    let stderr = String::from_utf8(out.stderr).unwrap();
    assert!(stderr.starts_with("capsule: error: nope.tum: "), "{stderr}");
}
