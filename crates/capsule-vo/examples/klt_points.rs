//! Tracks given points between two images with capsule-vo's pyramidal Lucas-Kanade and
//! prints one line per point, then the timings; `bench/klt_vs_opencv.py` runs it beside
//! OpenCV's `calcOpticalFlowPyrLK` on the same images and points.
//!
//! ```text
//! cargo build --release -p capsule-vo --example klt_points
//! target/release/examples/klt_points PREV.png NEXT.png POINTS.txt [RUNS] [--round-levels] [--corners N]
//! ```
//!
//! POINTS.txt: one `x y` a line. Output lines: `pt i x y status err`, `corner x y` (with
//! `--corners N`: our Shi-Tomasi corners of PREV, max N, quality 0.01, min distance 7, block
//! 3), and `pose_inliers N ransac M of K` (the essential matrix of the forward-backward-checked tracks with a guessed pinhole: focal length = width, centre principal point), `time_ms track median min` (pyramids of both images plus the forward track, as one
//! `calcOpticalFlowPyrLK` call), `time_ms track_reused ...` (the same with both pyramids rebuilt in place), `time_ms pyramid ...`, `time_ms checked ...` (with the
//! forward-backward check), `time_ms corners ...`.

use std::time::Instant;

use capsule_vo::{CornerParams, LkParams, LkTracker, good_features_to_track};
use nalgebra::Point2;

fn main() {
    if let Err(e) = run() {
        eprintln!("klt_points: {e}");
        std::process::exit(1);
    }
}

fn stats(mut ms: Vec<f64>) -> (f64, f64) {
    ms.sort_by(f64::total_cmp);
    (ms[ms.len() / 2], ms[0])
}

fn time<T>(runs: usize, mut f: impl FnMut() -> T) -> (f64, f64) {
    let _warm = f();
    let ms: Vec<f64> = (0..runs.max(1))
        .map(|_| {
            let t = Instant::now();
            std::hint::black_box(f());
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    stats(ms)
}

fn run() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut positional = Vec::new();
    let mut round = false;
    let mut corners = None;
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--round-levels" => round = true,
            "--corners" => corners = Some(it.next().ok_or("--corners needs a count")?.parse::<usize>()?),
            _ => positional.push(a.clone()),
        }
    }
    if positional.len() < 3 {
        return Err("usage: klt_points PREV NEXT POINTS.txt [RUNS] [--round-levels] [--corners N]".into());
    }
    let runs: usize = positional.get(3).map(|s| s.parse()).transpose()?.unwrap_or(20);
    let prev = capsule_vision::decode(&std::fs::read(&positional[0])?)?;
    let next = capsule_vision::decode(&std::fs::read(&positional[1])?)?;
    let mut points = Vec::new();
    for line in std::fs::read_to_string(&positional[2])?.lines() {
        let v: Vec<f32> = line.split_whitespace().map(str::parse).collect::<Result<_, _>>()?;
        if v.len() >= 2 {
            points.push(Point2::new(v[0], v[1]));
        }
    }
    let params = LkParams { round_levels: round, ..LkParams::default() };
    let mut tracker = LkTracker::new(params)?;
    let pp = tracker.pyramid(&prev)?;
    let pn = tracker.pyramid(&next)?;
    let tracks = tracker.track(&pp, &pn, &points, None)?;
    for (i, t) in tracks.iter().enumerate() {
        println!("pt {i} {:.6} {:.6} {} {:.6}", t.point.x, t.point.y, u8::from(t.ok()), t.error);
    }
    let checked = tracker.track_checked(&pp, &pn, &points)?;
    let kept = checked.iter().filter(|t| t.ok()).count();
    println!("checked_kept {kept} of {}", points.len());
    // The epipolar geometry of the checked tracks, with a guessed pinhole (focal length = the
    // image width, principal point at the centre): the inlier count on real frames.
    let (a, b): (Vec<_>, Vec<_>) =
        points.iter().zip(&checked).filter(|(_, t)| t.ok()).map(|(p, t)| (*p, t.point)).unzip();
    let (w, h) = (prev.width() as f64, prev.height() as f64);
    let k = capsule_vo::Intrinsics { fx: w, fy: w, cx: (w - 1.0) / 2.0, cy: (h - 1.0) / 2.0 };
    match capsule_vo::estimate_relative_pose(&k, &a, &b, &capsule_vo::RansacParams::default()) {
        Ok(p) => println!(
            "pose_inliers {} ransac {} of {} (iterations {})",
            p.cheirality_inliers,
            p.ransac_inliers,
            a.len(),
            p.iterations
        ),
        Err(e) => println!("pose_inliers none: {e}"),
    }
    let cparams = CornerParams { max_corners: corners.unwrap_or(1000), ..CornerParams::default() };
    if corners.is_some() {
        for c in good_features_to_track(&prev, &cparams)? {
            println!("corner {} {}", c.x, c.y);
        }
    }
    let (m, lo) = time(runs, || -> Result<usize, capsule_vo::VoError> {
        let a = tracker.pyramid(&prev)?;
        let b = tracker.pyramid(&next)?;
        Ok(tracker.track(&a, &b, &points, None)?.len())
    });
    println!("time_ms track {m:.4} {lo:.4}");
    // The same with the two pyramids' buffers reused (how a sequence runs: `Pyramid::rebuild`).
    let (mut a, mut b) = (tracker.pyramid(&prev)?, tracker.pyramid(&next)?);
    let (m, lo) = time(runs, || -> Result<usize, capsule_vo::VoError> {
        a.rebuild(&prev, &params)?;
        b.rebuild(&next, &params)?;
        Ok(tracker.track(&a, &b, &points, None)?.len())
    });
    println!("time_ms track_reused {m:.4} {lo:.4}");
    let (m, lo) = time(runs, || tracker.pyramid(&prev).map(|p| p.level_count()));
    println!("time_ms pyramid {m:.4} {lo:.4}");
    let (m, lo) = time(runs, || -> Result<usize, capsule_vo::VoError> {
        let a = tracker.pyramid(&prev)?;
        let b = tracker.pyramid(&next)?;
        Ok(tracker.track_checked(&a, &b, &points)?.len())
    });
    println!("time_ms checked {m:.4} {lo:.4}");
    let (m, lo) = time(runs, || good_features_to_track(&prev, &cparams).map(|c| c.len()));
    println!("time_ms corners {m:.4} {lo:.4}");
    Ok(())
}
