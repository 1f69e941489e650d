//! The geometric VO on one capsule-sim session, rendered in process (no MCAP), scaled by the
//! ground truth's travelled distance between keyframes, against the ground truth.
//!
//! ```text
//! cargo run --release -p capsule-vo --example sim_vo -j 1 -- [STOMACH CAMERA TRAJECTORY SECONDS [SEED]] [--gain-bias]
//! ```
//!
//! `--gain-bias`: the tracker with the brightness compensation `LkParams::gain_bias` (the
//! VO's default configuration tracks as OpenCV does).
//!
//! Defaults: stomach 4, camera 1, trajectory 4, 10 s, seed 1 (the session `capsule simulate
//! --stomach 4 --camera 1 --trajectory 4 --seconds 10` renders). Frames are the renderer's
//! RGB before JPEG, converted to grey; tracks are undistorted with the camera's model before
//! the pose is estimated. Printed: keyframes, losses, per-step errors, ATE (RMSE of keyframe
//! positions, no alignment: the trajectory starts, and restarts after a loss, at the true
//! pose) and the end drift. The travelled distance is the reference's by construction (each
//! step's norm is the truth's), so its error is 0 and not reported.

use std::time::Instant;

use capsule_sim::{CameraSpec, Session, SessionSpec};
use capsule_vision::{RawFormat, from_raw};
use capsule_vo::{GeometricVo, Intrinsics, StepOutcome, VoConfig, VoTrajectory, rotation_error_deg};
use nalgebra::{Point2, Unit, Vector2};

fn main() {
    if let Err(e) = run() {
        eprintln!("sim_vo: {e}");
        std::process::exit(1);
    }
}

fn run() -> Result<(), Box<dyn std::error::Error>> {
    let all: Vec<String> = std::env::args().skip(1).collect();
    let gain_bias = all.iter().any(|s| s == "--gain-bias");
    let a: Vec<String> = all.into_iter().filter(|s| !s.starts_with("--")).collect();
    let num = |i: usize, d: f64| a.get(i).map_or(Ok(d), |s| s.parse::<f64>());
    let spec = SessionSpec {
        stomach: num(0, 4.0)? as u32,
        camera: num(1, 1.0)? as u32,
        trajectory: num(2, 4.0)? as u32,
        seconds: num(3, 10.0)?,
        seed: num(4, 1.0)? as u64,
        frame_rate_hz: None,
        hall_rate_hz: 100.0,
    };
    let session = Session::new(spec.clone())?;
    let cam: CameraSpec = session.camera().clone();
    let k = Intrinsics { fx: cam.fx, fy: cam.fy, cx: cam.cx, cy: cam.cy };
    let undistort_cam = cam.clone();
    let undistort = move |p: Point2<f32>| {
        let d = Vector2::new((f64::from(p.x) - k.cx) / k.fx, (f64::from(p.y) - k.cy) / k.fy);
        undistort_cam.undistort(d)
    };
    let u2 = undistort.clone();
    let mut config = VoConfig::default();
    config.lk.gain_bias = gain_bias;
    let mut vo = GeometricVo::new(k, config)?.with_undistortion(Box::new(move |p: Point2<f32>| {
        let u = u2(p);
        Point2::new((u.x * k.fx + k.cx) as f32, (u.y * k.fy + k.cy) as f32)
    }));
    let verbose = std::env::var_os("SIM_VO_SAMPSON").is_some();
    let n = session.frame_count();
    let (w, h) = (cam.width as usize, cam.height as usize);
    let truth = |i: u64| session.camera_pose_at(session.frame_time_ns(i));
    let time_of = |i: u64| session.frame_time_ns(i) as f64 * 1e-9;
    let index_of = |t: f64| ((t * session.frame_rate_hz()).round() as u64).min(n.saturating_sub(1));
    let mut traj = VoTrajectory::new();
    let (mut keyframes, mut lost, mut frames_ms) = (0usize, 0usize, Vec::new());
    let (mut rot_errs, mut dir_errs, mut inliers) = (Vec::new(), Vec::new(), Vec::new());
    let mut render_ms = 0.0;
    for i in 0..n {
        let t0 = Instant::now();
        let rgb = session.frame_rgb(i);
        let grey = from_raw(&rgb, w, h, RawFormat::Rgb8)?;
        render_ms += t0.elapsed().as_secs_f64() * 1e3;
        let t1 = Instant::now();
        let outcome = vo.push_frame(time_of(i), &grey)?;
        frames_ms.push(t1.elapsed().as_secs_f64() * 1e3);
        match outcome {
            StepOutcome::Started { corners } => {
                println!("frame {i}: start, {corners} corners");
                traj.restart(time_of(i), truth(i))?;
            }
            StepOutcome::Lost { reason, corners } => {
                println!("frame {i}: lost ({reason}), restart with {corners} corners");
                lost += 1;
                traj.restart(time_of(i), truth(i))?;
            }
            StepOutcome::Keyframe(step) => {
                let from = truth(index_of(step.from_time_s));
                let inc = from.inverse() * truth(i);
                let norm = inc.translation.vector.norm();
                traj.push(&step, norm)?;
                keyframes += 1;
                let rot = rotation_error_deg(&step.rotation, &inc.rotation);
                let dir = if norm > 1e-9 {
                    step.direction.angle(&Unit::new_normalize(inc.translation.vector)).to_degrees()
                } else {
                    f64::NAN
                };
                rot_errs.push(rot);
                if dir.is_finite() {
                    dir_errs.push(dir);
                }
                inliers.push(step.inliers as f64);
                if verbose {
                    // RMS Sampson distance (px) of the step's inliers under the estimate and under the truth.
                    let rms = |e: &nalgebra::Matrix3<f64>| {
                        let s: f64 = step
                            .inlier_pairs
                            .iter()
                            .map(|(a, b)| capsule_vo::sampson_distance_sq(e, &undistort(*a), &undistort(*b)))
                            .sum();
                        (s / step.inlier_pairs.len().max(1) as f64).sqrt() * k.fx
                    };
                    let essential = |iso: &nalgebra::Isometry3<f64>| {
                        // X_later = R X_earlier + t from T_earlier_later.
                        let inv = iso.inverse();
                        let t = inv.translation.vector;
                        let tx = nalgebra::Matrix3::new(0.0, -t.z, t.y, t.z, 0.0, -t.x, -t.y, t.x, 0.0);
                        tx * inv.rotation.to_rotation_matrix().into_inner()
                    };
                    println!(
                        "    Sampson RMS of the inliers: estimate {:.3} px, truth {:.3} px",
                        rms(&essential(&step.increment(1.0))),
                        rms(&essential(&inc))
                    );
                }
                println!(
                    "frame {i}: keyframe, {} tracks, {} inliers, parallax {:.1} px, step {:.2} mm, rotation error {rot:.3} deg (sigma {:.3}), direction error {dir:.2} deg (sigma {:.2})",
                    step.tracked,
                    step.inliers,
                    step.parallax_px,
                    norm * 1e3,
                    step.rotation_sigma_deg,
                    step.direction_sigma_deg
                );
            }
            StepOutcome::Tracking { .. } | StepOutcome::Skipped => {}
        }
    }
    let kfs = traj.keyframes();
    let sq: Vec<f64> = kfs
        .iter()
        .map(|kf| (kf.pose.translation.vector - truth(index_of(kf.time_s)).translation.vector).norm_squared())
        .collect();
    let ate = (sq.iter().sum::<f64>() / sq.len().max(1) as f64).sqrt();
    let last = kfs.last().ok_or("no keyframe")?;
    // The true path up to the last keyframe.
    let path: f64 = (1..=index_of(last.time_s))
        .map(|i| (truth(i).translation.vector - truth(i - 1).translation.vector).norm())
        .sum();
    let end = (last.pose.translation.vector - truth(index_of(last.time_s)).translation.vector).norm();
    let stats = |v: &[f64]| {
        let m = v.iter().sum::<f64>() / v.len().max(1) as f64;
        let s = (v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / v.len().max(1) as f64).sqrt();
        (m, s)
    };
    let (rm, rs) = stats(&rot_errs);
    let (dm, ds) = stats(&dir_errs);
    let (im, _) = stats(&inliers);
    frames_ms.sort_by(f64::total_cmp);
    println!(
        "session stomach {} camera {} trajectory {} {} s seed {}{}: {n} frames {w}x{h}, {keyframes} keyframes, {lost} losses, mean inliers {im:.0}",
        spec.stomach,
        spec.camera,
        spec.trajectory,
        spec.seconds,
        spec.seed,
        if gain_bias { " (gain-bias LK)" } else { "" }
    );
    println!(
        "per step: rotation error {rm:.3} +- {rs:.3} deg, translation direction error {dm:.2} +- {ds:.2} deg; ATE (keyframes, no alignment) {:.2} mm; drift at the last keyframe ({:.2} s) {:.2} mm over a {:.1} mm path ({:.1} %)",
        ate * 1e3,
        last.time_s,
        end * 1e3,
        path * 1e3,
        100.0 * end / path.max(1e-12)
    );
    println!(
        "time per frame: VO median {:.2} ms, p90 {:.2} ms (rendering {:.1} ms a frame, not included)",
        frames_ms[frames_ms.len() / 2],
        frames_ms[frames_ms.len() * 9 / 10],
        render_ms / n.max(1) as f64
    );
    Ok(())
}
