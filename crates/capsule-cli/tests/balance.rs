//! Fusion over two replicas of each downstream service, all real processes on loopback
//! (`capsule serve preprocess|magloc|fusion`, the client `capsule stream`): sessions spread
//! evenly over the replicas (counted by the replicas' own metrics), a replica killed with
//! `kill -9` mid-session leaves its sessions to the survivor (they complete, with every
//! estimate), new sessions avoid it, and once it is back it is used again.
#![allow(clippy::unwrap_used)]

mod common;

use common::{Service, capsule, free_port, models_dir, scratch, url};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A network bundle: its flows continue exactly across a failover.
const NETWORK: &str = "fusion-20261217-60ed713d";
/// The classical VO in an EKF: its VO restarts its chain across a failover.
const EKF_VO: &str = "ekf-vo";

/// A simulated session (10 frames per second, to keep ten sessions at their pace on 2 cores).
fn session_file(dir: &Path, seconds: u32) -> PathBuf {
    let path = dir.join(format!("session-{seconds}.mcap"));
    let out = Command::new(capsule())
        .args(["simulate", "--stomach", "4", "--camera", "1", "--trajectory", "4", "--seed", "5", "--fps", "10"])
        .args(["--seconds", &seconds.to_string(), "--out"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    path
}

fn stream(port: u16, session: &Path, model: &str) -> Child {
    Command::new(capsule())
        .args(["stream", "--server", &url(port), "--model-version", model, "--idle-timeout", "30", "--realtime"])
        .arg(session)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// Waits for a client (at most `limit`): (success, stdout + stderr).
fn finish(child: Child, limit: Duration) -> (bool, String) {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(child.wait_with_output());
    });
    let out = rx.recv_timeout(limit).expect("the client did not end: the session hangs").unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    (out.status.success(), text)
}

/// "received N poses" of a client's summary.
fn poses(text: &str) -> usize {
    text.split("received ").nth(1).and_then(|r| r.split(' ').next()).and_then(|n| n.parse().ok()).unwrap_or(0)
}

/// Waits until `done` holds (polled), at most `limit`.
fn eventually(limit: Duration, what: &str, mut done: impl FnMut() -> bool) {
    let until = Instant::now() + limit;
    while !done() {
        assert!(Instant::now() < until, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn streams(s: &Service, name: &str) -> f64 {
    let metric = if name == "preprocess" { "preprocess_process_streams_total" } else { "magloc_track_streams_total" };
    s.metric(metric)
}

fn fusion_series(fusion: &Service, metric: &str, service: &str, endpoint: Option<u16>) -> f64 {
    match endpoint {
        Some(p) => fusion.metric(&format!("fusion_{metric}{{service=\"{service}\",endpoint=\"{}\"}}", url(p))),
        None => fusion.metric(&format!("fusion_{metric}_total{{service=\"{service}\"}}")),
    }
}

#[test]
fn sessions_spread_over_the_replicas_survive_a_killed_one_and_use_it_again_once_back() {
    let dir = scratch("balance", "spread");
    let short = session_file(&dir, 4);
    let long = session_file(&dir, 10);
    let (pa, pb, ma, mb, fp) = (free_port(), free_port(), free_port(), free_port(), free_port());
    let pre_a = Service::start(&dir, "preprocess", pa, &[]);
    let pre_b = Service::start(&dir, "preprocess", pb, &[]);
    let mut mag_a = Service::start(&dir, "magloc", ma, &[]);
    let mag_b = Service::start(&dir, "magloc", mb, &[]);
    let fusion_args: Vec<String> = [
        "--preprocess-addr",
        &format!("{},{}", url(pa), url(pb)),
        "--magloc-addr",
        &format!("{},{}", url(ma), url(mb)),
        "--models-dir",
        &models_dir().display().to_string(),
        "--data-dir",
        &dir.join("data").display().to_string(),
        "--max-sessions",
        "12",
        "--keepalive-ms",
        "500",
        "--downstream-health-ms",
        "300",
    ]
    .iter()
    .map(|s| (*s).to_string())
    .collect();
    let fusion = Service::start(&dir, "fusion", fp, &fusion_args);

    // Ten sessions at once: five on each replica of each service.
    let clients: Vec<Child> = (0..10).map(|_| stream(fp, &short, NETWORK)).collect();
    eventually(Duration::from_secs(30), "ten sessions open", || {
        streams(&pre_a, "preprocess") + streams(&pre_b, "preprocess") >= 10.0
    });
    let outputs: Vec<(bool, String)> = clients.into_iter().map(|c| finish(c, Duration::from_secs(120))).collect();
    for (ok, text) in &outputs {
        assert!(*ok, "{text}");
    }
    let spread = [
        streams(&pre_a, "preprocess"),
        streams(&pre_b, "preprocess"),
        streams(&mag_a, "magloc"),
        streams(&mag_b, "magloc"),
    ];
    println!("ten sessions: preprocess {} / {}, magloc {} / {}", spread[0], spread[1], spread[2], spread[3]);
    assert_eq!(spread, [5.0, 5.0, 5.0, 5.0], "sessions per replica");
    let short_poses = poses(&outputs[0].1);
    assert!(short_poses > 0 && outputs.iter().all(|(_, t)| poses(t) == short_poses), "{outputs:?}");

    // An uninterrupted run of the long session: the poses every session of it must get.
    let (ok, text) = finish(stream(fp, &long, NETWORK), Duration::from_secs(120));
    assert!(ok, "{text}");
    let long_poses = poses(&text);
    let (ok, text) = finish(stream(fp, &long, EKF_VO), Duration::from_secs(120));
    assert!(ok, "{text}");
    let long_vo_poses = poses(&text);

    // Four long sessions (classical VO, network, network, classical VO), opened one after the
    // other so that where each went is known (fusion's per-replica gauge): two on each replica.
    // kill -9 of the preprocess replica of the first (a VO session), then of a magloc replica,
    // mid-session.
    let models = [EKF_VO, NETWORK, NETWORK, EKF_VO];
    let on_pre = |p: u16| fusion_series(&fusion, "downstream_sessions", "preprocess", Some(p));
    let mut clients = Vec::new();
    let mut on_a = Vec::new();
    for (i, m) in models.iter().enumerate() {
        let a_before = on_pre(pa);
        clients.push(stream(fp, &long, m));
        eventually(Duration::from_secs(30), "the session open", || on_pre(pa) + on_pre(pb) == (i + 1) as f64);
        on_a.push(on_pre(pa) > a_before);
    }
    assert_eq!(on_a.iter().filter(|a| **a).count(), 2, "two sessions on each replica: {on_a:?}");
    // The replica of the first session (a VO one) is the victim.
    let (mut victim, survivor, victim_port) = if on_a[0] { (pre_a, pre_b, pa) } else { (pre_b, pre_a, pb) };
    let on_victim: Vec<bool> = on_a.iter().map(|a| *a == on_a[0]).collect();
    let before = (streams(&survivor, "preprocess"), streams(&mag_b, "magloc"));
    std::thread::sleep(Duration::from_secs(3));
    victim.kill();
    std::thread::sleep(Duration::from_secs(1));
    mag_a.kill();
    let outputs: Vec<(bool, String)> = clients.into_iter().map(|c| finish(c, Duration::from_secs(120))).collect();
    for (ok, text) in &outputs {
        assert!(*ok, "a session whose replica died must complete on the other: {text}");
    }
    let failovers = (
        fusion_series(&fusion, "downstream_failovers", "preprocess", None),
        fusion_series(&fusion, "downstream_failovers", "magloc", None),
    );
    let notices: Vec<usize> = outputs.iter().map(|(_, t)| t.matches("classical VO restarts").count()).collect();
    println!(
        "kill -9 of a preprocess and a magloc replica: failovers {failovers:?}; poses {:?} (uninterrupted: network \
         {long_poses}, ekf-vo {long_vo_poses}); on the killed preprocess {on_victim:?}; in-band VO restart notices \
         {notices:?}",
        outputs.iter().map(|(_, t)| poses(t)).collect::<Vec<_>>()
    );
    assert_eq!(failovers, (2.0, 2.0), "the two sessions on each killed replica moved");
    assert_eq!(
        (streams(&survivor, "preprocess") - before.0, streams(&mag_b, "magloc") - before.1),
        (2.0, 2.0),
        "each survivor took the two streams moved off its killed sibling"
    );
    for (i, (model, (_, text))) in models.iter().zip(&outputs).enumerate() {
        let expected = if *model == NETWORK { long_poses } else { long_vo_poses };
        // A network session's estimates continue exactly; a VO session's VO restarts (one
        // in-band notice) and every keyframe still gets its pose.
        assert_eq!(poses(text), expected, "{model}: {text}");
        let notice = usize::from(*model == EKF_VO && on_victim[i]);
        assert_eq!(notices[i], notice, "session {i} ({model}): {text}");
    }

    // New sessions avoid the dead replicas.
    let clients: Vec<Child> = (0..2).map(|_| stream(fp, &short, NETWORK)).collect();
    for c in clients {
        let (ok, text) = finish(c, Duration::from_secs(120));
        assert!(ok, "new sessions go to the survivors: {text}");
    }
    assert_eq!(fusion_series(&fusion, "downstream_replica_up", "preprocess", Some(victim_port)), 0.0);

    // Back on their ports: used again by new sessions.
    drop(victim);
    let pre_a = Service::start(&dir, "preprocess", victim_port, &[]);
    let mag_a = Service::start(&dir, "magloc", ma, &[]);
    eventually(Duration::from_secs(20), "the restarted replicas up", || {
        fusion_series(&fusion, "downstream_replica_up", "preprocess", Some(victim_port)) == 1.0
            && fusion_series(&fusion, "downstream_replica_up", "magloc", Some(ma)) == 1.0
    });
    let clients: Vec<Child> = (0..2).map(|_| stream(fp, &short, NETWORK)).collect();
    for c in clients {
        let (ok, text) = finish(c, Duration::from_secs(120));
        assert!(ok, "{text}");
    }
    println!(
        "after the restart: preprocess A took {}, magloc A {} of two new sessions",
        streams(&pre_a, "preprocess"),
        streams(&mag_a, "magloc")
    );
    assert_eq!((streams(&pre_a, "preprocess"), streams(&mag_a, "magloc")), (1.0, 1.0));
    drop((pre_a, survivor, mag_a, mag_b, fusion));
    std::fs::remove_dir_all(&dir).unwrap();
}
