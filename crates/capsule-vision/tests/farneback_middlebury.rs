//! Farneback against Middlebury ground truth and OpenCV's own error on the same pairs
//! (`tests/data/golden/farneback/opencv.json`, opencv-python-headless 5.1).
#![allow(clippy::unwrap_used, clippy::print_stdout)]

use capsule_vision::{Farneback, FarnebackParams, FlowField, Plane, decode, mean_endpoint_error};

const DATA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/data");

fn load(path: &str) -> Plane {
    let full = format!("{DATA}/{path}");
    let bytes = std::fs::read(&full).unwrap_or_else(|e| panic!("test data {full} missing: {e}"));
    decode(&bytes).unwrap()
}

fn truth(path: &str) -> FlowField {
    FlowField::read_flo(format!("{DATA}/{path}")).unwrap()
}

/// OpenCV's mean EPE for (sequence, parameter set), copied from `opencv.json` (the test also
/// checks the file still says so).
const OPENCV_EPE: [(&str, &str, f64); 6] = [
    ("RubberWhale", "class_defaults", 0.3276),
    ("RubberWhale", "tutorial", 0.3616),
    ("Dimetrodon", "class_defaults", 0.8588),
    ("Dimetrodon", "tutorial", 0.9367),
    ("Venus", "class_defaults", 1.4419),
    ("Venus", "tutorial", 1.4406),
];

/// The allowed ratio to OpenCV's error (issue 4).
const MAX_RATIO: f64 = 1.03;

fn params(name: &str) -> FarnebackParams {
    match name {
        "class_defaults" => FarnebackParams::OPENCV_DEFAULTS,
        "tutorial" => FarnebackParams::TUTORIAL,
        _ => unreachable!(),
    }
}

#[test]
fn golden_json_matches_the_constants() {
    let json = std::fs::read_to_string(format!("{DATA}/golden/farneback/opencv.json")).unwrap();
    for (seq, set, epe) in OPENCV_EPE {
        let block = &json[json.find(&format!("\"{seq}\": {{")).unwrap()..];
        let needle = format!("\"{set}\": {epe}");
        assert!(block[..block.find('}').unwrap()].contains(&needle), "{needle}");
    }
    // The parameter sets in the JSON are the ones used here.
    assert!(json.contains("\"levels\": 5") && json.contains("\"winsize\": 13"));
    assert!(json.contains("\"poly_sigma\": 1.1") && json.contains("\"poly_sigma\": 1.2"));
    assert!(json.contains("\"iterations\": 3") && json.contains("\"winsize\": 15"));
}

#[test]
fn middlebury_epe_within_103_percent_of_opencv() {
    let mut failures = Vec::new();
    for (seq, set, opencv) in OPENCV_EPE {
        let a = load(&format!("middlebury/{seq}/frame10.png"));
        let b = load(&format!("middlebury/{seq}/frame11.png"));
        let gt = truth(&format!("middlebury/{seq}/flow10.flo"));
        let fb = Farneback::new(params(set)).unwrap();
        let flow = fb.flow(&a, &b, None).unwrap();
        let (epe, n) = mean_endpoint_error(&flow, &gt).unwrap();
        let ratio = epe / opencv;
        println!("{seq:12} {set:15} EPE {epe:.4} (OpenCV {opencv:.4}, ratio {ratio:.4}, {n} px)");
        if ratio > MAX_RATIO {
            failures.push(format!("{seq}/{set}: {epe:.4} vs OpenCV {opencv:.4}"));
        }
    }
    assert!(failures.is_empty(), "{failures:?}");
}

#[test]
fn close_to_opencvs_own_flow_field() {
    let a = load("middlebury/RubberWhale/frame10.png");
    let b = load("middlebury/RubberWhale/frame11.png");
    let cv = truth("golden/farneback/RubberWhale_class_defaults.flo");
    let flow = Farneback::new(FarnebackParams::OPENCV_DEFAULTS).unwrap().flow(&a, &b, None).unwrap();
    let (diff, _) = mean_endpoint_error(&flow, &cv).unwrap();
    let max = flow
        .as_interleaved()
        .chunks_exact(2)
        .zip(cv.as_interleaved().chunks_exact(2))
        .map(|(p, q)| (p[0] - q[0]).hypot(p[1] - q[1]))
        .fold(0.0f32, f32::max);
    println!("RubberWhale class_defaults: mean |ours - OpenCV| {diff:.5} px, max {max:.4} px");
    assert!(diff < 0.01, "mean difference to OpenCV {diff}");
}

/// Tolerance of issue 4 for the synthetic pairs with exact constant flow.
const SYNTHETIC_TOLERANCE: f64 = 0.05;

fn epe_at(flow: &FlowField, gt: &FlowField, x: usize, y: usize) -> f64 {
    let (u, v) = flow.get(x, y).unwrap();
    let (tu, tv) = gt.get(x, y).unwrap();
    f64::from(u - tu).hypot(f64::from(v - tv))
}

#[test]
fn mysine_is_exact_everywhere() {
    // A textured pattern: the flow is observable at every pixel, so the whole-image mean EPE is
    // held to the tolerance, and the interior (10 px from the border) to a tenth of it.
    let a = load("middlebury/mysine/mysine9.png");
    let b = load("middlebury/mysine/mysine10.png");
    let gt = truth("middlebury/mysine/correct_mysine.flo");
    for set in ["class_defaults", "tutorial"] {
        let flow = Farneback::new(params(set)).unwrap().flow(&a, &b, None).unwrap();
        let (epe, _) = mean_endpoint_error(&flow, &gt).unwrap();
        let (mut s, mut n) = (0.0, 0);
        for y in 10..90 {
            for x in 10..90 {
                s += epe_at(&flow, &gt, x, y);
                n += 1;
            }
        }
        let interior = s / f64::from(n);
        println!("mysine {set}: mean EPE {epe:.4} px, interior {interior:.5} px");
        assert!(epe <= SYNTHETIC_TOLERANCE, "{set}: {epe}");
        assert!(interior <= SYNTHETIC_TOLERANCE / 10.0, "{set}: {interior}");
    }
}

#[test]
fn square_is_exact_where_observable() {
    // A uniform square on a uniform background: inside and outside it the flow is not
    // observable by any local method (aperture problem; the regularised solve returns ~0, as
    // OpenCV's does). Along straight edges the window's 2x2 system is rank one and the solve
    // with `1e-3` added to the determinant also returns ~0 rather than the normal flow (same in
    // OpenCV). So "exact" is checked where the image determines the flow: the full vector in
    // the 7x7 neighbourhoods of the four corners.
    // The square spans x 31..=70, y 29..=68 in square9.png.
    let a = load("middlebury/square/square9.png");
    let b = load("middlebury/square/square10.png");
    let gt = truth("middlebury/square/correct_square.flo");
    for set in ["class_defaults", "tutorial"] {
        let flow = Farneback::new(params(set)).unwrap().flow(&a, &b, None).unwrap();
        let mut worst_corner = 0.0f64;
        for (cx, cy) in [(31usize, 29usize), (70, 29), (31, 68), (70, 68)] {
            for y in cy - 3..=cy + 3 {
                for x in cx - 3..=cx + 3 {
                    worst_corner = worst_corner.max(epe_at(&flow, &gt, x, y));
                }
            }
        }
        let (epe_all, _) = mean_endpoint_error(&flow, &gt).unwrap();
        println!(
            "square {set}: corner max EPE {worst_corner:.4} px (whole-image mean EPE \
             {epe_all:.3}: flat areas and straight edges are unobservable)"
        );
        assert!(worst_corner <= SYNTHETIC_TOLERANCE, "{set}: {worst_corner}");
    }
}

#[test]
fn gaussian_window_and_initial_flow() {
    let a = load("middlebury/RubberWhale/frame10.png");
    let b = load("middlebury/RubberWhale/frame11.png");
    let gt = truth("middlebury/RubberWhale/flow10.flo");
    // OPTFLOW_FARNEBACK_GAUSSIAN: OpenCV's docs recommend a larger window with it.
    let gauss = FarnebackParams { gaussian_window: true, winsize: 17, ..FarnebackParams::OPENCV_DEFAULTS };
    let fb = Farneback::new(gauss).unwrap();
    let flow = fb.flow(&a, &b, None).unwrap();
    let (epe_gauss, _) = mean_endpoint_error(&flow, &gt).unwrap();
    println!("RubberWhale Gaussian window 17: EPE {epe_gauss:.4}");
    assert!(epe_gauss < 0.36, "{epe_gauss}");
    // OPTFLOW_USE_INITIAL_FLOW: starting from the box-window result and refining it again can
    // only stay as good (within a few percent) as the result itself.
    let fb = Farneback::new(FarnebackParams::OPENCV_DEFAULTS).unwrap();
    let first = fb.flow(&a, &b, None).unwrap();
    let (epe_first, _) = mean_endpoint_error(&first, &gt).unwrap();
    let again = fb.flow(&a, &b, Some(&first)).unwrap();
    let (epe_again, _) = mean_endpoint_error(&again, &gt).unwrap();
    println!("RubberWhale initial flow: EPE {epe_first:.4} -> {epe_again:.4}");
    assert!(epe_again < epe_first * 1.05, "{epe_again} vs {epe_first}");
    // The initial flow is really used: one level, one iteration, from the ground truth (unknown
    // pixels set to 0) beats the same from zero.
    let one = FarnebackParams { levels: 0, iterations: 1, ..FarnebackParams::OPENCV_DEFAULTS };
    let fb1 = Farneback::new(one).unwrap();
    let known: Vec<f32> = gt.as_interleaved().iter().map(|&v| if v.abs() < 1e9 { v } else { 0.0 }).collect();
    let init = FlowField::from_interleaved(gt.width(), gt.height(), known).unwrap();
    let (from_zero, _) = mean_endpoint_error(&fb1.flow(&a, &b, None).unwrap(), &gt).unwrap();
    let (from_truth, _) = mean_endpoint_error(&fb1.flow(&a, &b, Some(&init)).unwrap(), &gt).unwrap();
    println!("one level, one iteration: EPE from zero {from_zero:.4}, from ground truth {from_truth:.4}");
    assert!(from_truth < from_zero * 0.8, "{from_truth} vs {from_zero}");
    // A wrong-size initial flow is an error, not a panic.
    let small = FlowField::zeros(10, 10).unwrap();
    assert!(fb.flow(&a, &b, Some(&small)).is_err());
}
