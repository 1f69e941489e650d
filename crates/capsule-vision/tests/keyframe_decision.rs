//! The coarse keyframe decision (flow on frames reduced 4x, the pipeline's default) against the
//! paper's full-resolution decision and the true shift, around the threshold, on real texture
//! (Middlebury RubberWhale, upscaled to 900x700 and cropped to 640x480 windows).
#![allow(clippy::unwrap_used, clippy::print_stdout)]

use capsule_vision::conv::{resize_area, resize_bilinear};
use capsule_vision::{Farneback, FarnebackParams, Plane, decode};

const DATA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/data");

/// 640x480 windows of the upscaled frame, shifted by (dx, dy) whole pixels.
fn window(big: &Plane, dx: usize, dy: usize) -> Plane {
    let data = (0..480).flat_map(|y| (0..640).map(move |x| (x, y))).map(|(x, y)| big.get(x + dx, y + dy).unwrap());
    Plane::from_vec(640, 480, data.collect()).unwrap()
}

#[test]
fn reduced_decision_tracks_full_resolution() {
    let bytes = std::fs::read(format!("{DATA}/middlebury/RubberWhale/frame10.png")).unwrap();
    let big = resize_bilinear(&decode(&bytes).unwrap(), 900, 700).unwrap();
    let fb = Farneback::new(FarnebackParams::OPENCV_DEFAULTS).unwrap();
    let a = window(&big, 40, 40);
    for (dx, dy) in [(4usize, 2usize), (12, 8), (18, 9), (24, 12)] {
        let b = window(&big, 40 + dx, 40 + dy);
        let full = fb.flow(&a, &b, None).unwrap().mean_magnitude();
        let (sa, sb) = (resize_area(&a, 160, 120).unwrap(), resize_area(&b, 160, 120).unwrap());
        let coarse = fb.flow(&sa, &sb, None).unwrap().mean_magnitude() * 4.0;
        let truth = ((dx * dx + dy * dy) as f64).sqrt();
        println!("shift {truth:6.2} px: full-res mean {full:6.2}, reduced 4x mean {coarse:6.2}");
        // The window content moves by -(dx, dy): magnitudes compare directly.
        assert!((coarse - truth).abs() < 0.1 * truth + 0.5, "coarse {coarse} vs {truth}");
        // Full resolution underestimates large shifts (its pyramid stops at 3 levels above
        // 640x480, OpenCV's rule): the reduced decision is the closer one to the true motion.
        assert!((coarse - truth).abs() <= (full - truth).abs() + 0.5, "coarse {coarse} vs full {full}");
    }
}
