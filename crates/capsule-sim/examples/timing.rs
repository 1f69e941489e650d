//! Rough timing of the simulator's stages: `cargo run --release -p capsule-sim --example timing`.
use std::time::Instant;

use capsule_sim::{Session, SessionSpec, SimEvent};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let t = Instant::now();
    let s = Session::new(SessionSpec { seconds: 10.0, trajectory: 4, ..SessionSpec::default() })?;
    println!("build: {:?}", t.elapsed());
    let t = Instant::now();
    let n = 30;
    let mut rgb = Vec::new();
    for k in 0..n {
        rgb = s.frame_rgb(k);
    }
    println!("render: {:?}/frame", t.elapsed() / n as u32);
    let t = Instant::now();
    let renderer = capsule_sim::Renderer::new(s.camera());
    println!("camera tables: {:?}", t.elapsed());
    let t = Instant::now();
    for _ in 0..n {
        std::hint::black_box(renderer.encode_jpeg(&rgb)?);
    }
    println!("jpeg: {:?}/frame", t.elapsed() / n as u32);
    let t = Instant::now();
    let events = s.events(2).count();
    println!(
        "events (2 threads): {events} ({} frames) in {:?}, {:.1} frames/s",
        s.frame_count(),
        t.elapsed(),
        s.frame_count() as f64 / t.elapsed().as_secs_f64()
    );
    // The whole of `capsule simulate --stomach 0 --camera 0 --trajectory 4 --seconds 20 --seed 1`
    // but the MCAP writing: building the scene, then every event on 2 threads.
    let t = Instant::now();
    let spec = SessionSpec { stomach: 0, camera: 0, trajectory: 4, seconds: 20.0, seed: 1, ..SessionSpec::default() };
    let whole = Session::new(spec)?;
    let (mut frames, mut bytes) = (0u64, 0usize);
    for event in whole.events(2) {
        if let SimEvent::Frame(f) = event? {
            frames += 1;
            bytes += f.jpeg.len();
        }
    }
    println!(
        "whole 20 s session (build + events, 2 threads): {frames} frames, {:.1} MB of JPEG in {:?}, {:.1} frames/s",
        bytes as f64 / 1e6,
        t.elapsed(),
        frames as f64 / t.elapsed().as_secs_f64()
    );
    let t = Instant::now();
    for j in 0..1000 {
        std::hint::black_box(s.hall(j));
    }
    println!("hall: {:?}/sample", t.elapsed() / 1000);
    Ok(())
}
