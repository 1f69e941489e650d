//! Decoding real files: grey and colour PNGs, raw buffers, and bad input.
#![allow(clippy::unwrap_used)]

use capsule_vision::{FrameBytes, RawFormat, VisionError, decode, decode_frame};

const DATA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/data");

fn read(path: &str) -> Vec<u8> {
    let full = format!("{DATA}/{path}");
    std::fs::read(&full).unwrap_or_else(|e| panic!("test data {full} missing: {e}"))
}

#[test]
fn grey_and_colour_pngs() {
    let grey = decode(&read("middlebury/RubberWhale/frame10.png")).unwrap();
    assert_eq!((grey.width(), grey.height()), (584, 388));
    assert!(grey.data().iter().all(|v| (0.0..=255.0).contains(v)));
    let colour = decode(&read("middlebury/RubberWhale/color/frame10.png")).unwrap();
    assert_eq!((colour.width(), colour.height()), (584, 388));
    // Middlebury's grey frames are a luminance of the colour ones: BT.601 luma is close.
    let n = grey.data().len() as f64;
    let mean_abs: f64 = grey.data().iter().zip(colour.data()).map(|(&a, &b)| f64::from((a - b).abs())).sum::<f64>() / n;
    assert!(mean_abs < 3.0, "mean |grey - luma(colour)| = {mean_abs}");
}

#[test]
fn truncated_png_is_an_error_not_a_panic() {
    let bytes = read("middlebury/square/square9.png");
    // (Cutting only the trailing IEND chunk still decodes: the pixels are all there.)
    for cut in [0, 8, 20, bytes.len() / 2] {
        let r = decode(&bytes[..cut]);
        assert!(matches!(r, Err(VisionError::Decode(_))), "cut {cut}: {r:?}");
    }
}

#[test]
fn raw_frames_check_the_declared_size() {
    let rgb = vec![128u8; 4 * 3 * 3];
    let p = decode_frame(FrameBytes::Raw { bytes: &rgb, width: 4, height: 3, format: RawFormat::Rgb8 }).unwrap();
    assert!((p.get(3, 2).unwrap() - 128.0).abs() < 1e-3);
    let r = decode_frame(FrameBytes::Raw { bytes: &rgb, width: 4, height: 4, format: RawFormat::Rgb8 });
    assert!(matches!(r, Err(VisionError::SizeMismatch { expected: 48, actual: 36, .. })));
    let r = decode_frame(FrameBytes::Raw { bytes: &[], width: 0, height: 0, format: RawFormat::Gray8 });
    assert!(matches!(r, Err(VisionError::EmptyImage { .. })));
}
