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
    let (mut wall, mut cpu) = (Vec::new(), Vec::new());
    for k in 0..frames {
        let (t, c) = (Instant::now(), cpu_ns());
        std::hint::black_box(s.frame_rgb(k * 7 % s.frame_count()));
        wall.push(t.elapsed().as_secs_f64() * 1e3);
        cpu.push((cpu_ns() - c) * 1e-6);
    }
    for v in [&mut wall, &mut cpu] {
        v.sort_by(f64::total_cmp);
    }
    let n = wall.len();
    println!(
        "render wall min {:.2} median {:.2} ms; cpu min {:.2} median {:.2} ms",
        wall[0],
        wall[n / 2],
        cpu[0],
        cpu[n / 2]
    );
}
