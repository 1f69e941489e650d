//! `capsule locate` on the committed real recordings (against their OptiTrack ground truth,
//! read here independently of the command) and on a simulated session file.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use assert_cmd::Command;
use capsule_geometry::read_tum;
use nalgebra::{UnitQuaternion, Vector3};

const DATA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/data/magnetic-real");

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("capsule-cli-locate-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Ground truth per time step (first row of each 16-row group): time (s), position (m), axis.
fn truth(table: &Path) -> Vec<(f64, Vector3<f64>, Vector3<f64>)> {
    let text = std::fs::read_to_string(table).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |n: &str| header.iter().position(|h| *h == n).unwrap();
    let (m, mo, t) = (col("m_x"), col("m_ox"), col("timestamp"));
    let rows: Vec<Vec<f64>> =
        lines.filter(|l| !l.is_empty()).map(|l| l.split(',').map(|v| v.parse().unwrap()).collect()).collect();
    rows.chunks(16)
        .map(|g| {
            let r = &g[0];
            let at = |i: usize| Vector3::new(r[i], r[i + 1], r[i + 2]);
            (r[t], at(m) * 1e-3, UnitQuaternion::from_scaled_axis(at(mo)) * Vector3::z())
        })
        .collect()
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

#[test]
fn real_recordings_meet_the_targets() {
    let dir = scratch("real");
    for k in 1..=3 {
        let table = PathBuf::from(format!("{DATA}/data{k}_table.csv"));
        let (tum, diag) = (dir.join(format!("d{k}.tum")), dir.join(format!("d{k}.csv")));
        let out = Command::cargo_bin("capsule")
            .unwrap()
            .arg("locate")
            .arg(&table)
            .arg("--out")
            .arg(&tum)
            .arg("--diagnostics")
            .arg(&diag)
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let estimated = read_tum(&tum).unwrap();
        let truth = truth(&table);
        assert_eq!(estimated.len(), truth.len(), "one pose per time step");
        let (mut pos, mut ang) = (Vec::new(), Vec::new());
        for (est, (t, p, a)) in estimated.poses().iter().zip(&truth) {
            assert!((est.timestamp_s - t).abs() < 1e-6);
            pos.push((est.pose.translation.vector - p).norm() * 1e3);
            let axis = est.pose.rotation * Vector3::z();
            ang.push(axis.dot(a).clamp(-1.0, 1.0).acos().to_degrees());
        }
        let max = pos.iter().copied().fold(0.0, f64::max);
        let (med, med_ang) = (median(&mut pos), median(&mut ang));
        println!("recording {k}: median {med:.3} mm, max {max:.3} mm, median axis {med_ang:.3} deg");
        assert!(med <= 0.5 && max <= 1.5 && med_ang <= 2.0, "recording {k}: {med} {max} {med_ang}");
        // The diagnostics have a header and one row per step, all OK.
        let diag = std::fs::read_to_string(&diag).unwrap();
        let rows: Vec<&str> = diag.lines().skip(1).collect();
        assert_eq!(rows.len(), truth.len());
        assert!(rows.iter().all(|r| r.split(',').nth(2) == Some("OK")), "{diag}");
    }
}

#[test]
fn simulated_session_file_is_located() {
    let dir = scratch("mcap");
    let session = dir.join("s.mcap");
    let sim = Command::cargo_bin("capsule")
        .unwrap()
        .args(["simulate", "--seconds", "0.3", "--trajectory", "3", "--seed", "5", "--out"])
        .arg(&session)
        .output()
        .unwrap();
    assert!(sim.status.success(), "{}", String::from_utf8_lossy(&sim.stderr));
    let (tum, truth, diag) = (dir.join("s.tum"), dir.join("truth.tum"), dir.join("s.csv"));
    let out = Command::cargo_bin("capsule")
        .unwrap()
        .arg("locate")
        .arg(&session)
        .arg("--out")
        .arg(&tum)
        .arg("--truth-out")
        .arg(&truth)
        .arg("--diagnostics")
        .arg(&diag)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let (est, truth) = (read_tum(&tum).unwrap(), read_tum(&truth).unwrap());
    assert_eq!(est.len(), 30, "100 Hz for 0.3 s");
    assert_eq!(truth.len(), est.len());
    for (e, t) in est.poses().iter().zip(truth.poses()) {
        assert_eq!(e.timestamp_s, t.timestamp_s);
        assert!((e.pose.translation.vector - t.pose.translation.vector).norm() < 2e-3);
    }
}

#[test]
fn bad_invocations_are_refused_clearly() {
    let dir = scratch("bad");
    let run = |args: &[&str]| {
        let out = Command::cargo_bin("capsule").unwrap().arg("locate").args(args).output().unwrap();
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let out = dir.join("x.tum");
    let out = out.to_str().unwrap();
    let table = format!("{DATA}/data1_table.csv");
    let err = run(&[&table, "--out", out, "--workspace-min", "0,0,0"]);
    assert!(err.contains("both --workspace-min and --workspace-max"), "{err}");
    let err = run(&[&table, "--out", out, "--workspace-min", "-0.1,0,0", "--workspace-max", "0,0"]);
    assert!(err.contains("three numbers each"), "{err}");
    let err = run(&["/nonexistent/x_table.csv", "--out", out]);
    assert!(err.contains("cannot read /nonexistent/x_table.csv"), "{err}");
    let other = dir.join("other.csv");
    std::fs::write(&other, "id\n").unwrap();
    let err = run(&[other.to_str().unwrap(), "--out", out]);
    assert!(err.contains("pass --background"), "{err}");
}
