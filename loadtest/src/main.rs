//! `capsule-loadtest`: opens K concurrent capsule sessions against a Fusion service, each
//! streaming 30 fps frames and 100 Hz Hall samples at real time, and reports end-to-end
//! latency (client send -> pose received) and throughput for each K of a sweep, and the largest
//! K the service sustains.
//!
//! The sessions replay one pre-rendered simulated clip (forwards, then backwards, and so on, so
//! the motion stays continuous), with fresh sequence numbers and timestamps: the generator
//! itself costs next to nothing. A session counts as sustained when its p99 latency measured
//! from each frame's *scheduled* send time (so time the client spent held back by backpressure
//! counts too) is under the limit and it never fell more than the limit behind its schedule.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context as _, bail};
use capsule_cluster::client::{self, Pacing, ReceivedEstimate, StreamOptions, StreamReport};
use capsule_cluster::eval::{LatencyStats, ms};
use capsule_cluster::session::Replay;
use capsule_cluster::{Cluster, ClusterConfig, Input, RecordedSession, models};
use capsule_proto::v1::fusion_client::FusionClient;
use capsule_sim::SessionSpec;
use clap::Parser;
use serde::Serialize;

#[derive(Debug, Parser)]
#[command(name = "capsule-loadtest", version, about = "Concurrent 30 fps sessions against a Fusion service")]
struct Args {
    /// URL of a running Fusion service.
    #[arg(long, required_unless_present = "in_process", conflicts_with = "in_process")]
    server: Option<String>,
    /// Start preprocess, magloc and fusion in this process on loopback and load them.
    #[arg(long)]
    in_process: bool,
    /// Model registry for --in-process (default: models/).
    #[arg(long, requires = "in_process", conflicts_with = "random_weights")]
    models: Option<PathBuf>,
    /// Random-weights bundles for --in-process (the same compute as trained ones).
    #[arg(long, requires = "in_process")]
    random_weights: bool,
    /// Fusion answers every frame (--in-process), so latency is measured per frame.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    every_frame: bool,
    /// Numbers of concurrent sessions to run, one step each.
    #[arg(long, value_delimiter = ',', default_value = "1,2,3,4,6,8")]
    sessions: Vec<usize>,
    /// Measured seconds per step.
    #[arg(long, default_value_t = 20.0)]
    seconds: f64,
    /// Seconds at the start of each session not measured.
    #[arg(long, default_value_t = 3.0)]
    warmup: f64,
    /// Length of the pre-rendered clip the sessions replay, seconds.
    #[arg(long, default_value_t = 4.0)]
    clip_seconds: f64,
    /// Stomach, camera, trajectory level and seed of the clip.
    #[arg(long, default_value_t = 4)]
    stomach: u32,
    #[arg(long, default_value_t = 1)]
    camera: u32,
    #[arg(long, default_value_t = 4)]
    trajectory: u32,
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Model version the sessions ask for (default: the service's default).
    #[arg(long, default_value = "")]
    model_version: String,
    /// The latency limit of a sustained step, milliseconds.
    #[arg(long, default_value_t = 100.0)]
    p99_limit_ms: f64,
    /// Keep going after two consecutive steps that were not sustained.
    #[arg(long)]
    full_sweep: bool,
    /// Write the results as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Overload (--in-process): the cluster admits at most this many sessions (its
    /// `--max-sessions`) while the steps open more; the rest must be refused RESOURCE_EXHAUSTED
    /// at once, and the admitted ones keep their latency. Default: the largest step.
    #[arg(long, requires = "in_process")]
    admit: Option<usize>,
    /// With --server: a process of the deployment to account for, `NAME=PID` (repeatable, e.g.
    /// `fusion=1234`): each step reports the CPU cores those processes kept busy together and
    /// each one's resident memory after the step (from /proc; Linux).
    #[arg(long = "watch-pid", value_parser = parse_watched, requires = "server")]
    watch_pids: Vec<Watched>,
}

/// A server process the load test accounts for (`--watch-pid NAME=PID`).
#[derive(Debug, Clone, PartialEq)]
struct Watched {
    name: String,
    pid: u32,
}

fn parse_watched(s: &str) -> Result<Watched, String> {
    let (name, pid) = s.split_once('=').ok_or_else(|| format!("expected NAME=PID, got {s:?}"))?;
    let pid: u32 = pid.trim().parse().map_err(|_| format!("{pid:?} is not a process id (in {s:?})"))?;
    let name = name.trim();
    if name.is_empty() || name.contains(['|', ' ']) {
        return Err(format!("the name in {s:?} must be non-empty, without spaces or '|'"));
    }
    Ok(Watched { name: name.into(), pid })
}

#[derive(Debug, Serialize)]
struct Step {
    sessions: usize,
    seconds: f64,
    frames_sent: u64,
    frames_per_second: f64,
    poses: usize,
    poses_per_second: f64,
    p50_ms: Option<f64>,
    p99_ms: Option<f64>,
    max_ms: Option<f64>,
    keyframe_p50_ms: Option<f64>,
    keyframe_p99_ms: Option<f64>,
    p99_from_schedule_ms: Option<f64>,
    max_send_lag_ms: f64,
    in_band_errors: usize,
    failed_sessions: Vec<String>,
    /// Sessions refused RESOURCE_EXHAUSTED (the admission cap), and the slowest refusal.
    refused: usize,
    slowest_refusal_ms: Option<f64>,
    /// This process's resident memory after the step and its peak so far, MiB (with
    /// --in-process: the cluster and the clients together).
    rss_mib: Option<f64>,
    peak_rss_mib: Option<f64>,
    cpu_cores_busy: Option<f64>,
    load_average: Option<String>,
    sustained: bool,
    /// `--watch-pid`: the watched processes' CPU cores busy over the step, together.
    server_cpu_cores_busy: Option<f64>,
    /// `--watch-pid`: each watched process's resident memory after the step and its peak, MiB.
    server_rss_mib: Vec<(String, Option<f64>, Option<f64>)>,
}

/// CPU seconds this process has used (user + system), from /proc (Linux; 100 ticks a second).
fn process_cpu_seconds() -> Option<f64> {
    cpu_seconds_of("self")
}

/// CPU seconds process `pid` (`self` or a number) has used, from /proc/PID/stat.
fn cpu_seconds_of(pid: &str) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the command name (which is in parentheses and may hold spaces).
    let rest = stat.rsplit_once(')')?.1;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = fields.get(11)?.parse().ok()?;
    let stime: f64 = fields.get(12)?.parse().ok()?;
    Some((utime + stime) / 100.0)
}

/// A `/proc/self/status` memory field (`VmRSS`, `VmHWM`), MiB.
fn memory_mib(field: &str) -> Option<f64> {
    memory_mib_of("self", field)
}

/// A `/proc/PID/status` memory field, MiB.
fn memory_mib_of(pid: &str, field: &str) -> Option<f64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with(field))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

fn load_average() -> Option<String> {
    let s = std::fs::read_to_string("/proc/loadavg").ok()?;
    Some(s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
}

fn opt_ms(l: Option<LatencyStats>, f: impl Fn(&LatencyStats) -> Duration) -> Option<f64> {
    l.map(|l| ms(f(&l)))
}

#[allow(clippy::too_many_arguments)]
async fn run_step(
    url: &str,
    k: usize,
    clip: &Arc<Vec<Input>>,
    template: &RecordedSession,
    frame_interval_ns: u64,
    args: &Args,
) -> anyhow::Result<Step> {
    let total_ns = ((args.warmup + args.seconds) * 1e9) as u64;
    let warmup = Duration::from_secs_f64(args.warmup);
    let mut clients = Vec::with_capacity(k);
    for _ in 0..k {
        // One connection per session, as separate clients would have.
        let channel = client::connect(url).await?;
        clients.push(
            FusionClient::new(channel)
                .max_decoding_message_size(capsule_service::DEFAULT_MAX_MESSAGE_BYTES)
                .max_encoding_message_size(capsule_service::DEFAULT_MAX_MESSAGE_BYTES),
        );
    }
    let watched_cpu =
        || -> Option<f64> { args.watch_pids.iter().map(|w| cpu_seconds_of(&w.pid.to_string())).sum::<Option<f64>>() };
    let server_cpu_before = watched_cpu();
    let cpu_before = process_cpu_seconds();
    let began = Instant::now();
    let mut tasks = Vec::with_capacity(k);
    for (i, mut fusion) in clients.into_iter().enumerate() {
        let start = template.start_message(&format!("load-{k}-{i}"), &args.model_version, None, false);
        let inputs = Replay::new(clip.clone(), frame_interval_ns, total_ns);
        // Sessions start spread over one frame interval, as independent cameras would.
        let stagger = Duration::from_nanos(frame_interval_ns * i as u64 / k as u64);
        tasks.push(tokio::spawn(async move {
            tokio::time::sleep(stagger).await;
            let options = StreamOptions { pacing: Pacing::RealTime { speed: 1.0 }, ..StreamOptions::default() };
            let asked = Instant::now();
            let report =
                client::stream_session(&mut fusion, start, inputs, &options, &mut |_: &ReceivedEstimate| {}).await;
            (report, asked.elapsed())
        }));
    }
    let mut reports: Vec<StreamReport> = Vec::with_capacity(k);
    let mut refused = 0;
    let mut slowest_refusal: Option<Duration> = None;
    for t in tasks {
        let (report, took) = t.await.context("a session task failed")?;
        // Refused by the admission cap: not a failure of the service, and not in the latency.
        if matches!(&report.status, Err(s) if s.code() == tonic::Code::ResourceExhausted) && report.poses().count() == 0
        {
            refused += 1;
            slowest_refusal = Some(slowest_refusal.map_or(took, |d| d.max(took)));
            continue;
        }
        reports.push(report);
    }
    let elapsed = began.elapsed().as_secs_f64();
    let cpu = cpu_before.zip(process_cpu_seconds()).map(|(a, b)| (b - a) / elapsed);
    let server_cpu = if args.watch_pids.is_empty() {
        None
    } else {
        server_cpu_before.zip(watched_cpu()).map(|(a, b)| (b - a) / elapsed)
    };
    let server_rss = args
        .watch_pids
        .iter()
        .map(|w| {
            let pid = w.pid.to_string();
            (w.name.clone(), memory_mib_of(&pid, "VmRSS:"), memory_mib_of(&pid, "VmHWM:"))
        })
        .collect();

    let measured = |r: &StreamReport| -> Vec<ReceivedEstimate> {
        r.poses().filter(|e| e.received_after >= warmup).cloned().collect()
    };
    let mut all = Vec::new();
    let mut keyframes = Vec::new();
    let mut scheduled = Vec::new();
    let mut failed = Vec::new();
    let mut errors = 0;
    let mut lag = Duration::ZERO;
    let mut frames_sent = 0;
    let mut poses = 0;
    for (i, r) in reports.iter().enumerate() {
        if let Err(s) = &r.status {
            failed.push(format!("session {i}: {:?}: {}", s.code(), s.message()));
        }
        errors += r.errors().count();
        lag = lag.max(r.max_send_lag);
        frames_sent += r.frames_sent;
        let m = measured(r);
        poses += m.len();
        all.extend(m.iter().filter_map(|e| e.latency));
        keyframes.extend(m.iter().filter(|e| e.estimate.keyframe).filter_map(|e| e.latency));
        scheduled.extend(m.iter().filter_map(|e| e.latency_from_schedule));
    }
    let (l_all, l_key, l_sched) = (LatencyStats::of(&all), LatencyStats::of(&keyframes), LatencyStats::of(&scheduled));
    let limit = args.p99_limit_ms;
    let sustained = failed.is_empty() && l_sched.is_some_and(|l| ms(l.p99) < limit) && ms(lag) < limit;
    Ok(Step {
        sessions: k,
        seconds: elapsed,
        frames_sent,
        frames_per_second: frames_sent as f64 / elapsed,
        poses,
        // Over the measured part: the whole step but its warm-up.
        poses_per_second: poses as f64 / (elapsed - args.warmup).max(1e-9),
        p50_ms: opt_ms(l_all, |l| l.p50),
        p99_ms: opt_ms(l_all, |l| l.p99),
        max_ms: opt_ms(l_all, |l| l.max),
        keyframe_p50_ms: opt_ms(l_key, |l| l.p50),
        keyframe_p99_ms: opt_ms(l_key, |l| l.p99),
        p99_from_schedule_ms: opt_ms(l_sched, |l| l.p99),
        max_send_lag_ms: ms(lag),
        in_band_errors: errors,
        failed_sessions: failed,
        refused,
        slowest_refusal_ms: slowest_refusal.map(ms),
        rss_mib: memory_mib("VmRSS:"),
        peak_rss_mib: memory_mib("VmHWM:"),
        cpu_cores_busy: cpu,
        load_average: load_average(),
        sustained,
        server_cpu_cores_busy: server_cpu,
        server_rss_mib: server_rss,
    })
}

fn fmt(v: Option<f64>) -> String {
    v.map_or_else(|| "-".into(), |v| format!("{v:.1}"))
}

fn print_row(s: &Step, watched: bool) {
    let server = if watched {
        let rss: Vec<String> =
            s.server_rss_mib.iter().map(|(name, now, peak)| format!("{name} {} / {}", fmt(*now), fmt(*peak))).collect();
        format!(" {} | {} |", s.server_cpu_cores_busy.map_or_else(|| "-".into(), |c| format!("{c:.2}")), rss.join(", "))
    } else {
        String::new()
    };
    println!(
        "| {} | {} | {} | {:.1} | {:.1} | {} | {} | {} | {} | {} | {} | {:.0} | {} | {} | {} | {} | {} |{server}",
        s.sessions,
        s.sessions - s.refused,
        if s.refused == 0 {
            "0".to_string()
        } else {
            format!("{} (slowest {} ms)", s.refused, fmt(s.slowest_refusal_ms))
        },
        s.frames_per_second,
        s.poses_per_second,
        fmt(s.p50_ms),
        fmt(s.p99_ms),
        fmt(s.max_ms),
        fmt(s.keyframe_p50_ms),
        fmt(s.keyframe_p99_ms),
        fmt(s.p99_from_schedule_ms),
        s.max_send_lag_ms,
        s.in_band_errors + s.failed_sessions.len(),
        s.cpu_cores_busy.map_or_else(|| "-".into(), |c| format!("{c:.2}")),
        s.load_average.as_deref().unwrap_or("-"),
        if s.sustained { "yes" } else { "no" },
        match (s.rss_mib, s.peak_rss_mib) {
            (Some(now), Some(peak)) => format!("{now:.0} / {peak:.0}"),
            _ => "-".into(),
        },
    );
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    if args.sessions.is_empty() || args.sessions.contains(&0) {
        bail!("--sessions takes positive numbers, e.g. 1,2,4");
    }
    for (name, v) in [("--seconds", args.seconds), ("--warmup", args.warmup), ("--clip-seconds", args.clip_seconds)] {
        if !(v.is_finite() && v >= 0.0) {
            bail!("{name} must be a non-negative number of seconds, got {v}");
        }
    }
    let spec = SessionSpec {
        stomach: args.stomach,
        camera: args.camera,
        trajectory: args.trajectory,
        seconds: args.clip_seconds.max(0.2),
        seed: args.seed,
        frame_rate_hz: None,
        hall_rate_hz: 100.0,
    };
    eprintln!("rendering a {} s clip to replay ...", spec.seconds);
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let clip = tokio::task::spawn_blocking(move || RecordedSession::simulate(spec, "loadtest", threads, &mut || {}))
        .await
        .context("the renderer failed")??;
    let frame_interval_ns = (1e9 / clip.header.camera.frame_rate_hz.max(1.0)) as u64;
    let inputs = Arc::new(clip.inputs.clone());
    let max_k = args.sessions.iter().copied().max().unwrap_or(1);

    let tmp_models = std::env::temp_dir().join(format!("capsule-loadtest-models-{}", std::process::id()));
    let (cluster, url) = if args.in_process {
        let models_dir = if args.random_weights {
            models::write_random(&tmp_models, 1)?;
            tmp_models.clone()
        } else {
            let dir = args.models.clone().unwrap_or_else(|| PathBuf::from("models"));
            if models::find(&dir)?.0.is_none() {
                bail!("{} has no fusion and DVO bundles; pass --models DIR or --random-weights", dir.display());
            }
            dir
        };
        let config = ClusterConfig {
            max_sessions: args.admit.unwrap_or(max_k).max(1),
            estimate_every_frame: args.every_frame,
            ..ClusterConfig::loopback(models_dir, std::env::temp_dir().join("capsule-loadtest-recordings"))
        };
        let cluster = Cluster::start(&config).await?;
        let url = cluster.fusion_url();
        eprintln!("in-process cluster: fusion {url}");
        (Some(cluster), url)
    } else {
        (None, args.server.clone().unwrap_or_default())
    };

    println!(
        "load test against {url}: {} s measured per step after {} s warm-up, 30 fps sessions replaying a {} s clip (stomach {}, camera {}, trajectory {}); latency = client send -> pose received, ms",
        args.seconds, args.warmup, args.clip_seconds, args.stomach, args.camera, args.trajectory
    );
    println!();
    let watched = !args.watch_pids.is_empty();
    if let Some(w) = args.watch_pids.iter().find(|w| cpu_seconds_of(&w.pid.to_string()).is_none()) {
        bail!("--watch-pid {}={}: no such process (or /proc is not readable)", w.name, w.pid);
    }
    println!(
        "| sessions | admitted | refused | frames/s sent | poses/s | p50 | p99 | max | keyframe p50 | keyframe p99 | p99 from schedule | max send lag | errors | CPU cores busy | load avg | sustained | RSS / peak MiB |{}",
        if watched { " server CPU cores busy | server RSS / peak MiB |" } else { "" }
    );
    println!(
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |{}",
        if watched { " --- | --- |" } else { "" }
    );
    let mut steps = Vec::new();
    let mut misses = 0;
    for &k in &args.sessions {
        let step = run_step(&url, k, &inputs, &clip, frame_interval_ns, &args).await?;
        print_row(&step, watched);
        for f in &step.failed_sessions {
            eprintln!("  {f}");
        }
        misses = if step.sustained { 0 } else { misses + 1 };
        steps.push(step);
        if misses >= 2 && !args.full_sweep {
            eprintln!("two steps in a row not sustained: stopping the sweep (--full-sweep to go on)");
            break;
        }
    }
    let best = steps.iter().filter(|s| s.sustained).map(|s| s.sessions).max();
    println!();
    match best {
        Some(k) => println!("sessions sustained with p99 < {} ms (from schedule): {k}", args.p99_limit_ms),
        None => println!("no step was sustained with p99 < {} ms", args.p99_limit_ms),
    }
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&steps)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    if let Some(cluster) = cluster {
        cluster.shutdown_and_wait().await?;
    }
    let _ = std::fs::remove_dir_all(&tmp_models);
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn a_watched_process_is_name_equals_pid() {
        assert_eq!(parse_watched("fusion=42"), Ok(Watched { name: "fusion".into(), pid: 42 }));
        assert!(parse_watched("fusion").unwrap_err().contains("NAME=PID"));
        assert!(parse_watched("fusion=x").unwrap_err().contains("not a process id"));
        assert!(parse_watched("=42").unwrap_err().contains("non-empty"));
    }

    #[test]
    fn this_process_is_accounted_for_through_proc() {
        let pid = std::process::id().to_string();
        assert!(cpu_seconds_of(&pid).is_some_and(|s| s >= 0.0));
        assert!(memory_mib_of(&pid, "VmRSS:").is_some_and(|m| m > 0.0));
        assert_eq!(cpu_seconds_of("4294967295"), None);
    }
}
