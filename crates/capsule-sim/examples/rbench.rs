//! Render time per frame, single thread: wall and on-CPU time (from /proc/thread-self/schedstat,
//! which leaves out time the thread waited for a core on a loaded machine).
use std::time::Instant;

fn cpu_ns() -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next().and_then(|v| v.parse().ok()))
        .unwrap_or(f64::NAN)
}

fn main() {
    let frames: u64 = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(40);
    let s = capsule_sim::Session::new(capsule_sim::SessionSpec { seconds: 10.0, trajectory: 4, ..Default::default() })
        .expect("session");
    let mut wall = Vec::new();
    let cpu0 = cpu_ns();
    for k in 0..frames {
        let t = Instant::now();
        std::hint::black_box(s.frame_rgb(k * 7 % s.frame_count()));
        wall.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let cpu = (cpu_ns() - cpu0) * 1e-6 / frames as f64;
    wall.sort_by(f64::total_cmp);
    println!("render wall min {:.2} median {:.2} ms; cpu mean {cpu:.2} ms", wall[0], wall[wall.len() / 2]);
}
