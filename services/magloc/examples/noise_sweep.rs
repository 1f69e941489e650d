//! Magnetic-only accuracy against Hall sensor noise, on simulated sessions' trajectories.
//!
//! `cargo run --release -p capsule-magloc-service --example noise_sweep [-- NOISE_UT...]`
//!
//! For each noise level (uT RMS per channel), re-samples the default rig along the
//! trajectories of a few simulated sessions (levels 1-6) and runs the magloc service's
//! `TrackSession` on them: position RMS error of the magnet, axis error, the share of OK fits,
//! and the CPU time of a sample's fit (median, 99th percentile, mean: tracking, and the global
//! re-initialisations it falls back to).
#![allow(clippy::unwrap_used)]

use capsule_magloc_service::config::SolverDefaults;
use capsule_magloc_service::{convert, session};
use capsule_proto::v1;
use capsule_sim::{Session, SessionSpec};
use nalgebra::Vector3;

fn main() {
    let levels: Vec<f64> = std::env::args().skip(1).filter_map(|a| a.parse().ok()).collect();
    let levels = if levels.is_empty() { vec![0.3, 1.0, 2.0, 4.0, 8.0] } else { levels };
    println!("noise_uT  fits  ok%   pos_rms_mm  pos_median_mm  axis_rms_deg  fit_p50_ms  fit_p99_ms  fit_mean_ms");
    for noise in levels {
        let (mut n, mut ok, mut se, mut ae) = (0usize, 0usize, 0.0, 0.0);
        let mut errs = Vec::new();
        let mut fit_ms = Vec::new();
        for trajectory in 1..=6 {
            let spec = SessionSpec {
                stomach: trajectory % 5,
                camera: 1,
                trajectory,
                seconds: 20.0,
                seed: 11,
                ..Default::default()
            };
            let session = Session::new(spec).unwrap();
            let mut rig = session.rig().clone();
            rig.noise_t = noise * 1e-6;
            let start = v1::TrackStart {
                layout: Some(convert::layout_to_proto(&rig.array, "hall-8x8", Some(rig.background_t))),
                coils: Some(convert::coils_to_proto(&rig.coils)),
                magnet: Some(v1::MagnetDescription { moment_am2: rig.magnet.moment_am2(), fit_moment: false }),
                options: None,
                resume_state: Vec::new(),
            };
            let mut tracker = session::start(&start, &SolverDefaults::default()).unwrap();
            for j in 0..session.hall_count() {
                let h = session.hall(j);
                let t = h.timestamp_ns as f64 * 1e-9;
                let reading = rig.sample(t, &h.camera_pose, 0x5EED ^ (j << 8) ^ trajectory as u64);
                let sample = v1::HallSample {
                    sequence: j,
                    timestamp_ns: h.timestamp_ns,
                    values_t: reading.values,
                    coil_currents_a: reading.currents_a,
                    layout: None,
                };
                let (pose, _) = session::answer(&mut tracker, &sample);
                n += 1;
                fit_ms.push(pose.fit_latency_ns as f64 * 1e-6);
                if pose.status != v1::FitStatus::Ok as i32 {
                    continue;
                }
                ok += 1;
                let p = pose.position_m.unwrap();
                let a = pose.axis.unwrap();
                let e = (Vector3::new(p.x, p.y, p.z) - reading.magnet_position_m).norm();
                se += e * e;
                errs.push(e);
                let ang = Vector3::new(a.x, a.y, a.z).normalize().dot(&reading.magnet_axis).clamp(-1.0, 1.0).acos();
                ae += ang * ang;
            }
        }
        errs.sort_by(f64::total_cmp);
        fit_ms.sort_by(f64::total_cmp);
        let fit_q =
            |q: f64| fit_ms.get(((fit_ms.len() as f64 - 1.0) * q).round() as usize).copied().unwrap_or(f64::NAN);
        let k = ok.max(1) as f64;
        println!(
            "{noise:8.2}  {n:5} {:5.1}  {:10.3}  {:13.3}  {:12.2}  {:10.3}  {:10.3}  {:11.3}",
            100.0 * ok as f64 / n as f64,
            1e3 * (se / k).sqrt(),
            1e3 * errs.get(errs.len() / 2).copied().unwrap_or(f64::NAN),
            (ae / k).sqrt().to_degrees(),
            fit_q(0.5),
            fit_q(0.99),
            fit_ms.iter().sum::<f64>() / fit_ms.len().max(1) as f64
        );
    }
}
