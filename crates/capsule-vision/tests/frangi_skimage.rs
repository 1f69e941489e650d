//! Frangi vesselness against scikit-image 0.26 (`tests/data/golden/frangi/skimage.json`).
#![allow(clippy::unwrap_used, clippy::print_stdout)]

use capsule_vision::conv::Border;
use capsule_vision::npy::read_npy;
use capsule_vision::{FrangiParams, Plane, decode, frangi};

const DATA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/data");

/// Required Pearson correlation with every golden map (issue 4).
const MIN_PEARSON: f64 = 0.99;
/// Documented bound on the largest absolute difference to a golden map (responses are in
/// [0, 1]). Measured on the four goldens: at most 4.1e-7 (f32 arithmetic against scikit-image's
/// float64); the bound leaves headroom for other compilers' rounding and FMA contraction.
const MAX_ABS_DIFF: f64 = 1e-5;

/// Bound for the approximate mode `downsample_from = Some(2.0)` (scales 2-4 at half
/// resolution, their maximum response interpolated). Measured on the four goldens:
/// Pearson >= 0.9992, max |diff| <= 0.085 (a few pixels at the edges of thin structures),
/// mean |diff| <= 1.5e-3.
const FAST_MAX_ABS_DIFF: f64 = 0.1;

fn load(path: &str) -> Plane {
    let full = format!("{DATA}/{path}");
    let bytes = std::fs::read(&full).unwrap_or_else(|e| panic!("test data {full} missing: {e}"));
    decode(&bytes).unwrap().scaled(1.0 / 255.0)
}

fn compare(a: &[f32], b: &[f32]) -> (f64, f64, f64) {
    let diffs = a.iter().zip(b).map(|(&x, &y)| f64::from((x - y).abs()));
    let max = diffs.clone().fold(0.0, f64::max);
    let mean = diffs.sum::<f64>() / a.len() as f64;
    (pearson(a, b), max, mean)
}

fn pearson(a: &[f32], b: &[f32]) -> f64 {
    let n = a.len() as f64;
    let ma = a.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
    let mb = b.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.iter().zip(b) {
        let (dx, dy) = (f64::from(x) - ma, f64::from(y) - mb);
        sab += dx * dy;
        saa += dx * dx;
        sbb += dy * dy;
    }
    sab / (saa * sbb).sqrt()
}

#[test]
fn matches_skimage_goldens() {
    let json = std::fs::read_to_string(format!("{DATA}/golden/frangi/skimage.json")).unwrap();
    assert!(json.contains("\"gamma\": 0.058823529411764705"));
    assert!(json.contains("\"mode\": \"reflect\"") && json.contains("\"black_ridges\": true"));
    let cases = [
        ("vessels.png", None, "vessels_sigmas_1_4.npy"),
        ("vessels.png", Some(1.0 / 17.0), "vessels_sigmas_1_4_gamma15.npy"),
        ("middlebury/RubberWhale/frame10.png", None, "rubberwhale_sigmas_1_4.npy"),
        ("middlebury/RubberWhale/frame10.png", Some(1.0 / 17.0), "rubberwhale_sigmas_1_4_gamma15.npy"),
    ];
    let mut failures = Vec::new();
    for (input, gamma, golden) in cases {
        let path = if input.starts_with("middlebury") { input.to_string() } else { format!("golden/frangi/{input}") };
        assert!(json.contains(&format!("\"{golden}\"")));
        let img = load(&path);
        let params = FrangiParams {
            sigmas: vec![1.0, 2.0, 3.0, 4.0],
            alpha: 0.5,
            beta: 0.5,
            gamma,
            black_ridges: true,
            border: Border::Reflect,
            downsample_from: None,
        };
        let ours = frangi(&img, &params).unwrap();
        let expect = read_npy(format!("{DATA}/golden/frangi/{golden}")).unwrap();
        assert_eq!((ours.width(), ours.height()), (expect.width(), expect.height()));
        let r = pearson(ours.data(), expect.data());
        let max = ours.data().iter().zip(expect.data()).map(|(&a, &b)| f64::from((a - b).abs())).fold(0.0, f64::max);
        let peak = expect.data().iter().copied().fold(0.0f32, f32::max);
        println!("{golden:38} pearson {r:.6} max|diff| {max:.2e} (golden max {peak:.4})");
        if r < MIN_PEARSON || max > MAX_ABS_DIFF {
            failures.push(format!("{golden}: r {r}, max diff {max}"));
        }
        // The approximate mode (scales >= 2 at half resolution).
        let fast = FrangiParams { downsample_from: Some(2.0), ..params };
        let approx = frangi(&img, &fast).unwrap();
        let (r, max, mean) = compare(approx.data(), expect.data());
        println!("  downsample_from 2: pearson {r:.6} max|diff| {max:.2e} mean|diff| {mean:.2e}");
        if r < MIN_PEARSON || max > FAST_MAX_ABS_DIFF {
            failures.push(format!("fast {golden}: r {r}, max diff {max}"));
        }
    }
    assert!(failures.is_empty(), "{failures:?}");
}
