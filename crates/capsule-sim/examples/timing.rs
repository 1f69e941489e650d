//! Rough timing of the simulator's stages: `cargo run --release -p capsule-sim --example timing`.
use std::time::Instant;

use capsule_sim::{Session, SessionSpec};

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
    let t = Instant::now();
    for j in 0..1000 {
        std::hint::black_box(s.hall(j));
    }
    println!("hall: {:?}/sample", t.elapsed() / 1000);
    Ok(())
}
