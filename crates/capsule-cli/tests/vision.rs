//! `capsule flow` / `capsule vessels` wired to the kernels: figures against the goldens.
#![allow(clippy::unwrap_used)]

use std::path::PathBuf;

use assert_cmd::Command;

fn data(rel: &str) -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/data")).join(rel)
}

#[test]
fn flow_epe_on_rubberwhale_is_within_3_percent_of_opencv() {
    let dir = std::env::temp_dir().join(format!("capsule-cli-flow-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("flow.flo");
    let o = Command::cargo_bin("capsule")
        .unwrap()
        .arg("flow")
        .arg(data("middlebury/RubberWhale/frame10.png"))
        .arg(data("middlebury/RubberWhale/frame11.png"))
        .arg("--out")
        .arg(&out)
        .arg("--epe")
        .arg(data("middlebury/RubberWhale/flow10.flo"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8(o.stdout).unwrap();
    let epe: f64 = text.split_whitespace().nth(3).unwrap().parse().unwrap();
    // OpenCV 5.1's figure for these parameters (class defaults), from golden/farneback/opencv.json.
    assert!(epe <= 1.03 * 0.3276, "{text}");
    let flo = std::fs::read(&out).unwrap();
    assert_eq!(&flo[..4], b"PIEH");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn vessels_match_scikit_image() {
    let dir = std::env::temp_dir().join(format!("capsule-cli-vessels-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("map.npy");
    let o = Command::cargo_bin("capsule")
        .unwrap()
        .arg("vessels")
        .arg(data("golden/frangi/vessels.png"))
        .args(["--sigmas", "1,2,3,4", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ours = capsule_vision::npy::read_npy(&out).unwrap();
    let golden = capsule_vision::npy::read_npy(data("golden/frangi/vessels_sigmas_1_4.npy")).unwrap();
    let (a, b) = (ours.data(), golden.data());
    assert_eq!(a.len(), b.len());
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().map(|&v| f64::from(v)).sum::<f64>() / n, b.iter().map(|&v| f64::from(v)).sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.iter().zip(b) {
        let (dx, dy) = (f64::from(x) - ma, f64::from(y) - mb);
        sab += dx * dy;
        saa += dx * dx;
        sbb += dy * dy;
    }
    let r = sab / (saa * sbb).sqrt();
    assert!(r >= 0.99, "Pearson {r}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_inputs_are_one_line_errors() {
    let o = Command::cargo_bin("capsule")
        .unwrap()
        .arg("flow")
        .arg(data("middlebury/RubberWhale/frame10.png"))
        .arg(data("middlebury/Venus/frame11.png"))
        .arg("--epe")
        .arg(data("middlebury/Venus/flow10.flo"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8(o.stderr).unwrap();
    assert_eq!(err.lines().count(), 1, "{err}");
    let o = Command::cargo_bin("capsule")
        .unwrap()
        .args(["vessels", "/nonexistent.png", "--out", "/tmp/x.npy"])
        .output()
        .unwrap();
    assert!(String::from_utf8(o.stderr).unwrap().contains("cannot read /nonexistent.png"));
}
