//! How often this machine takes the CPU away from a running thread: one thread does the same
//! fixed arithmetic in chunks of about 1 ms, back to back, and the wall time of every chunk is
//! kept. On an idle bare-metal core every chunk takes the median; a chunk several times longer
//! is time the thread was runnable (running, as far as the guest kernel knows) but got no CPU:
//! a hypervisor holding the virtual CPU, or another task. The guest's own preemptions are
//! counted separately (`getrusage`-style, from /proc/self/status).
//!
//! ```sh
//! cargo run --release -p capsule-service --example stall_probe -- [SECONDS]
//! ```
#![allow(clippy::unwrap_used, clippy::print_stdout)]

use std::time::{Duration, Instant};

fn involuntary_switches() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    status.lines().find_map(|l| l.strip_prefix("nonvoluntary_ctxt_switches:")).and_then(|v| v.trim().parse().ok())
}

fn steal_ms() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let steal: f64 = stat.lines().next()?.split_whitespace().nth(8)?.parse().ok()?;
    Some(steal * 10.0)
}

fn main() {
    let seconds: f64 = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(15.0);
    // Calibrate a chunk of about 1 ms.
    let mut acc = 1.0f64;
    let mut work = |iterations: u64| {
        for _ in 0..iterations {
            acc = std::hint::black_box(acc * 1.000_000_1 + 1e-9);
        }
    };
    let t = Instant::now();
    work(1_000_000);
    let per = t.elapsed().as_secs_f64() / 1e6;
    let iterations = ((1e-3 / per) as u64).max(1);
    let (switches_before, steal_before) = (involuntary_switches(), steal_ms());
    let started = Instant::now();
    let mut ms = Vec::new();
    while started.elapsed() < Duration::from_secs_f64(seconds) {
        let t = Instant::now();
        work(iterations);
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let switches = involuntary_switches().zip(switches_before).map(|(a, b)| a - b);
    let steal = steal_ms().zip(steal_before).map(|(a, b)| a - b);
    let mut sorted = ms.clone();
    sorted.sort_by(f64::total_cmp);
    let q = |p: f64| sorted[((sorted.len() - 1) as f64 * p).round() as usize];
    let median = q(0.5);
    let lost: f64 = ms.iter().map(|m| (m - median).max(0.0)).sum();
    let count = |limit: f64| ms.iter().filter(|&&m| m > limit).count();
    println!(
        "{} chunks of {median:.3} ms (median) over {seconds} s: p99 {:.3} ms, p99.9 {:.3} ms, max {:.3} ms",
        ms.len(),
        q(0.99),
        q(0.999),
        sorted[sorted.len() - 1]
    );
    println!(
        "chunks over 5 ms: {}, over 10 ms: {}, over 20 ms: {}; time lost {lost:.0} ms ({:.2} %)",
        count(5.0),
        count(10.0),
        count(20.0),
        100.0 * lost / (seconds * 1e3)
    );
    println!(
        "involuntary context switches: {}; CPU steal reported by the kernel (all CPUs): {}",
        switches.map_or("n/a".into(), |s| s.to_string()),
        steal.map_or("n/a".into(), |s| format!("{s:.0} ms"))
    );
}
