//! Timing of the vision kernels at 640x480 (one thread). Run with
//! `cargo run --release -p capsule-vision --example vision_bench [-- RUNS]`.
//! Inputs: Middlebury RubberWhale frame10/frame11 resized bilinearly to 640x480 (the same inputs
//! `bench/compare_opencv.py` gives OpenCV and scikit-image).
#![allow(clippy::print_stdout, clippy::unwrap_used)]

use std::time::Instant;

use capsule_vision::conv::resize_bilinear;
use capsule_vision::{
    EnhanceAt, EnhanceParams, Farneback, FarnebackParams, FrameBytes, FrameOutcome, FrangiParams, Pipeline,
    PipelineConfig, Plane, decode, enhance_vessels, frangi, frangi_parallel,
};

const DATA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/data");

fn load(name: &str) -> Plane {
    let bytes = std::fs::read(format!("{DATA}/middlebury/RubberWhale/{name}")).unwrap();
    resize_bilinear(&decode(&bytes).unwrap(), 640, 480).unwrap()
}

fn time<T>(runs: usize, mut f: impl FnMut() -> T) -> (f64, f64, f64) {
    let _warm = f();
    let mut ms: Vec<f64> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            std::hint::black_box(f());
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    ms.sort_by(f64::total_cmp);
    let pct = |p: f64| ms[((ms.len() - 1) as f64 * p).round() as usize];
    (pct(0.5), pct(0.99), ms[0])
}

fn main() {
    let runs: usize = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(20);
    let a = load("frame10.png");
    let b = load("frame11.png");
    println!("capsule-vision bench, 640x480, {runs} runs, one thread (median / p99 / min, ms)");

    let report = |name: &str, (p50, p99, min): (f64, f64, f64)| {
        println!("{name:58} {p50:8.2} {p99:8.2} {min:8.2}");
    };
    for (label, params) in [
        ("farneback class defaults (levels 5, win 13, it 10)", FarnebackParams::OPENCV_DEFAULTS),
        ("farneback tutorial (levels 3, win 15, it 3)", FarnebackParams::TUTORIAL),
    ] {
        let fb = Farneback::new(params).unwrap();
        report(label, time(runs, || fb.flow(&a, &b, None).unwrap()));
        let pa = fb.prepare(&a).unwrap();
        let pb = fb.prepare(&b).unwrap();
        report("  of which: prepare one frame (pyramid + expansion)", time(runs, || fb.prepare(&b).unwrap()));
        report("  of which: flow from prepared frames", time(runs, || fb.flow_prepared(&pa, &pb, None).unwrap()));
    }
    let scaled = a.scaled(1.0 / 255.0);
    let fp = FrangiParams::default();
    report("frangi sigmas 1-4 (reflect, gamma None)", time(runs, || frangi(&scaled, &fp).unwrap()));
    report("frangi sigmas 1-4, 2 threads (frangi_parallel)", time(runs, || frangi_parallel(&scaled, &fp, 2).unwrap()));
    let fast = FrangiParams { downsample_from: Some(2.0), ..FrangiParams::default() };
    report("frangi sigmas 1-4, scales >= 2 at half resolution", time(runs, || frangi(&scaled, &fast).unwrap()));
    report(
        "frangi sigmas 1-4, half resolution >= 2, 2 threads",
        time(runs, || frangi_parallel(&scaled, &fast, 2).unwrap()),
    );
    let ep = EnhanceParams::default();
    report(
        "vessel enhancement (defaults: frangi 1-4, >= 2 at half res)",
        time(runs, || enhance_vessels(&a, &ep).unwrap()),
    );

    // The whole per-frame path on a synthetic 640x480 PNG sequence: windows of the upscaled
    // RubberWhale frame moving 2 px right and 1 px down per frame (a keyframe every ~9 frames).
    let big = resize_bilinear(&load("frame10.png"), 900, 700).unwrap();
    let frames: Vec<Vec<u8>> = (0..(3 * runs).max(60))
        .map(|i| {
            let (ox, oy) = ((2 * i) % 250, i % 200);
            let px: Vec<u8> = (0..480)
                .flat_map(|y| (0..640).map(move |x| (x, y)))
                .map(|(x, y)| big.get(x + ox, y + oy).unwrap().round().clamp(0.0, 255.0) as u8)
                .collect();
            let img = image::GrayImage::from_raw(640, 480, px).unwrap();
            let mut png = Vec::new();
            img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
            png
        })
        .collect();
    let paper_order = || PipelineConfig {
        enhance: Some(EnhanceParams::default()),
        enhance_at: EnhanceAt::FullResolution,
        ..PipelineConfig::default()
    };
    let cases: [(&str, PipelineConfig, usize); 3] = [
        ("per-frame path, defaults (enhancement at flow resolution)", PipelineConfig::default(), 1),
        ("per-frame path, enhancement at full resolution (sigmas 1-4), 1 thread", paper_order(), 1),
        ("per-frame path, enhancement at full resolution, 2 threads (Frangi)", paper_order(), 2),
    ];
    for (label, mut config, threads) in cases {
        if let Some(e) = config.enhance.as_mut() {
            e.threads = threads;
        }
        let mut pipe = Pipeline::new(config).unwrap();
        let mut ms = Vec::new();
        let mut keyframes = 0;
        let mut stages = [0.0f64; 5];
        for f in &frames {
            let t = Instant::now();
            let r = pipe.process(FrameBytes::Encoded(f)).unwrap();
            ms.push(t.elapsed().as_secs_f64() * 1e3);
            keyframes += usize::from(matches!(r.outcome, FrameOutcome::Keyframe { .. }));
            let tm = r.timings;
            for (s, d) in stages.iter_mut().zip([tm.decode, tm.enhance, tm.decide, tm.flow, tm.quantize]) {
                *s += d.as_secs_f64() * 1e3 / frames.len() as f64;
            }
        }
        ms.sort_by(f64::total_cmp);
        let pct = |p: f64| ms[((ms.len() - 1) as f64 * p).round() as usize];
        report(&format!("{label} ({} frames, {keyframes} keyframes)", frames.len()), (pct(0.5), pct(0.99), ms[0]));
        println!(
            "  mean per stage: decode {:.2}, enhance {:.2}, decide {:.2}, flow {:.2}, quantize {:.2} ms",
            stages[0], stages[1], stages[2], stages[3], stages[4]
        );
    }
}
