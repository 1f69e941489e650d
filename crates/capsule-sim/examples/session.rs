//! The benchmark session of BENCHMARKS.md without the MCAP writing (capsule-sim does not depend
//! on capsule-record): `capsule simulate --stomach 0 --camera 0 --trajectory 4 --seconds 20
//! --seed 1`'s scene build and events, rendered and JPEG-encoded on `THREADS` threads (default
//! 2). Run it under `/usr/bin/time -v` for CPU time and peak memory:
//! `cargo run --release -p capsule-sim --example session -- [THREADS]`.
use std::time::Instant;

use capsule_sim::{Session, SessionSpec, SimEvent};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let threads: usize = std::env::args().nth(1).map(|s| s.parse()).transpose()?.unwrap_or(2);
    let t = Instant::now();
    let spec = SessionSpec { stomach: 0, camera: 0, trajectory: 4, seconds: 20.0, seed: 1, ..SessionSpec::default() };
    let session = Session::new(spec)?;
    let build = t.elapsed();
    let (mut frames, mut halls, mut bytes) = (0u64, 0u64, 0usize);
    for event in session.events(threads) {
        match event? {
            SimEvent::Frame(f) => {
                frames += 1;
                bytes += f.jpeg.len();
            }
            SimEvent::Hall(_) => halls += 1,
        }
    }
    let all = t.elapsed();
    println!(
        "{frames} frames ({:.1} MB of JPEG), {halls} Hall samples on {threads} threads: build {build:?}, total {all:?}, {:.1} frames/s",
        bytes as f64 / 1e6,
        frames as f64 / all.as_secs_f64()
    );
    Ok(())
}
