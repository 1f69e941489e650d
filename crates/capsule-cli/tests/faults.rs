//! Faults with real processes: the services run as separate OS processes (`capsule serve
//! preprocess|magloc|fusion`), the client is `capsule stream`, and the faults are what a
//! deployment meets: `kill -9` of each service mid-session, a downstream that stops answering
//! without closing its connection (a proxy in the test that blackholes traffic), a slow
//! downstream. Each session must end with a defined status naming what failed (or complete), and
//! the surviving services must serve the next session; a killed fusion loses at most about a
//! second of its recording.
#![allow(clippy::unwrap_used)]

mod common;

use common::{Service, capsule, free_port, models_dir, scratch, url};
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicU8, Ordering};
use std::time::{Duration, Instant};

use capsule_record::{SessionEvent, SessionReader};

/// The fault tests run one at a time (each starts three services and paces a session in real
/// time: side by side on two cores they would measure each other).
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// The bundle the fault sessions use: the network needs both downstream services.
const NETWORK: &str = "fusion-20261217-60ed713d";

fn fusion_args(preprocess: u16, magloc: u16, data: &Path) -> Vec<String> {
    vec![
        "--preprocess-addr".into(),
        url(preprocess),
        "--magloc-addr".into(),
        url(magloc),
        "--models-dir".into(),
        models_dir().display().to_string(),
        "--data-dir".into(),
        data.display().to_string(),
        // A silent peer is detected within about two keepalive intervals.
        "--keepalive-ms".into(),
        "500".into(),
    ]
}

/// A simulated session file (the held-out stomach), written once per test.
fn session_file(dir: &Path, seconds: u32) -> PathBuf {
    let path = dir.join("session.mcap");
    let out = Command::new(capsule())
        .args(["simulate", "--stomach", "4", "--camera", "1", "--trajectory", "4", "--seed", "5"])
        .args(["--seconds", &seconds.to_string(), "--out"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    path
}

/// `capsule stream` against fusion on `port`, at the session's pace.
fn stream(port: u16, session: &Path, extra: &[&str]) -> Child {
    Command::new(capsule())
        .args(["stream", "--server", &url(port), "--model-version", NETWORK, "--idle-timeout", "20"])
        .args(extra)
        .arg(session)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// Waits for a client to end (at most `limit`), returning (success, stdout + stderr, time).
fn finish(child: Child, limit: Duration) -> (bool, String, Duration) {
    let started = Instant::now();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(child.wait_with_output());
    });
    let out = rx.recv_timeout(limit).expect("the client did not end: the session hangs").unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    (out.status.success(), text, started.elapsed())
}

#[test]
fn kill_9_of_a_downstream_ends_the_session_naming_it_and_fusion_serves_on_after_its_restart() {
    let _serial = serial();
    let dir = scratch("faults", "kill-downstream");
    let session = session_file(&dir, 8);
    for (victim, named) in [("preprocess", "preprocessing service"), ("magloc", "magnetic localizer")] {
        let (pp, mp, fp) = (free_port(), free_port(), free_port());
        let mut preprocess = Service::start(&dir, "preprocess", pp, &[]);
        let mut magloc = Service::start(&dir, "magloc", mp, &[]);
        let _fusion = Service::start(&dir, "fusion", fp, &fusion_args(pp, mp, &dir.join("data")));
        let client = stream(fp, &session, &["--realtime"]);
        std::thread::sleep(Duration::from_secs(3));
        let killed_at = Instant::now();
        if victim == "preprocess" {
            preprocess.kill()
        } else {
            magloc.kill()
        }
        let (ok, text, _) = finish(client, Duration::from_secs(60));
        let ended_after = killed_at.elapsed();
        assert!(!ok, "the session cannot complete without {victim}: {text}");
        assert!(text.contains("Unavailable") || text.contains("UNAVAILABLE"), "{victim}: {text}");
        assert!(text.contains(named), "the status names the {named}: {text}");
        assert!(ended_after < Duration::from_secs(15), "ended {ended_after:?} after the kill: {text}");
        println!(
            "kill -9 {victim}: the session ended {ended_after:?} later with: {}",
            text.lines().last().unwrap_or("")
        );
        // The victim restarts on its port; fusion reconnects for the next session.
        let restarted = Service::start(&dir, victim, if victim == "preprocess" { pp } else { mp }, &[]);
        if victim == "preprocess" {
            preprocess = restarted
        } else {
            magloc = restarted
        }
        let (ok, text, _) = finish(stream(fp, &session, &[]), Duration::from_secs(120));
        assert!(ok, "after {victim} restarted, a session runs: {text}");
        drop((preprocess, magloc));
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn kill_9_of_fusion_loses_at_most_about_a_second_of_the_recording() {
    let _serial = serial();
    let dir = scratch("faults", "kill-fusion");
    let session = session_file(&dir, 8);
    let data = dir.join("data");
    let (pp, mp, fp) = (free_port(), free_port(), free_port());
    let _preprocess = Service::start(&dir, "preprocess", pp, &[]);
    let _magloc = Service::start(&dir, "magloc", mp, &[]);
    let mut fusion = Service::start(&dir, "fusion", fp, &fusion_args(pp, mp, &data));
    let started = Instant::now();
    let client = stream(fp, &session, &["--realtime", "--record", "--session-id", "killed"]);
    std::thread::sleep(Duration::from_millis(4_500));
    // At the session's pace, the client had sent every input up to the time since it started
    // (less its own start-up, which only makes the loss below look larger than it is).
    let sent_s = started.elapsed().as_secs_f64();
    fusion.kill();
    let (ok, text, _) = finish(client, Duration::from_secs(60));
    assert!(!ok, "{text}");
    let recording = data.join("killed.mcap");
    let mut first: Option<u64> = None;
    let mut last = 0u64;
    let mut frames = 0;
    let mut truncated = false;
    for event in SessionReader::open(&recording).unwrap() {
        match event {
            Ok(SessionEvent::Frame(f)) => {
                first.get_or_insert(f.timestamp_ns);
                last = last.max(f.timestamp_ns);
                frames += 1;
            }
            Ok(_) => {}
            // A killed writer leaves its open chunk unfinished: the reader yields every flushed
            // message, then says where the file ends.
            Err(capsule_record::RecordError::Truncated { .. }) => {
                truncated = true;
                break;
            }
            Err(e) => panic!("the recording is damaged beyond its last flush: {e}"),
        }
    }
    assert!(truncated, "a file of a killed recorder cannot be complete");
    let recorded_s = (last - first.unwrap()) as f64 * 1e-9;
    let lost_s = sent_s - recorded_s;
    println!(
        "kill -9 fusion after {sent_s:.2} s: {frames} frames recorded, up to {recorded_s:.2} s: {lost_s:.2} s lost"
    );
    assert!(frames > 0, "nothing of the session was recorded");
    assert!(lost_s < 1.5, "lost {lost_s:.2} s of the recording ({recorded_s:.2} s of {sent_s:.2} s)");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// How the proxy treats traffic: forward, delay each read, or hold everything (blackhole: the
/// connection stays open, nothing passes).
const FORWARD: u8 = 0;
const SLOW: u8 = 1;
const BLACKHOLE: u8 = 2;

/// A TCP proxy on a free port to `target`, its behaviour switched through `mode`.
fn proxy(target: u16, mode: Arc<AtomicU8>) -> u16 {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    std::thread::spawn(move || {
        for inbound in listener.incoming() {
            let Ok(inbound) = inbound else { continue };
            let Ok(outbound) = std::net::TcpStream::connect(("127.0.0.1", target)) else { continue };
            for (from, to) in [(inbound.try_clone().unwrap(), outbound.try_clone().unwrap()), (outbound, inbound)] {
                let mode = mode.clone();
                std::thread::spawn(move || pump(from, to, &mode));
            }
        }
    });
    port
}

fn pump(mut from: std::net::TcpStream, mut to: std::net::TcpStream, mode: &AtomicU8) {
    use std::io::{Read, Write};
    let mut buf = vec![0u8; 16 * 1024];
    loop {
        match mode.load(Ordering::Relaxed) {
            // Hold the sockets, read nothing, write nothing.
            BLACKHOLE => {
                std::thread::sleep(Duration::from_millis(50));
                continue;
            }
            SLOW => std::thread::sleep(Duration::from_millis(15)),
            _ => {}
        }
        let n = match from.read(&mut buf) {
            Ok(0) | Err(_) => {
                let _ = to.shutdown(std::net::Shutdown::Write);
                return;
            }
            Ok(n) => n,
        };
        while mode.load(Ordering::Relaxed) == BLACKHOLE {
            std::thread::sleep(Duration::from_millis(50));
        }
        if to.write_all(&buf[..n]).is_err() {
            return;
        }
    }
}

#[test]
fn a_blackholed_downstream_ends_the_session_within_the_keepalive_and_a_slow_one_only_slows_it() {
    let _serial = serial();
    let dir = scratch("faults", "blackhole");
    let session = session_file(&dir, 6);
    let (pp, mp, fp) = (free_port(), free_port(), free_port());
    let _preprocess = Service::start(&dir, "preprocess", pp, &[]);
    let _magloc = Service::start(&dir, "magloc", mp, &[]);
    let mode = Arc::new(AtomicU8::new(SLOW));
    let via = proxy(pp, mode.clone());
    let _fusion = Service::start(&dir, "fusion", fp, &fusion_args(via, mp, &dir.join("data")));

    // Slow: every read through the proxy waits 15 ms. The session completes, every pose answered.
    let (ok, text, took) = finish(stream(fp, &session, &[]), Duration::from_secs(180));
    assert!(ok, "a slow downstream slows the session, it does not fail it: {text}");
    println!("slow preprocess (15 ms per read): the 6 s session completed in {took:?}");

    // Blackhole mid-session: nothing passes, the connection stays open.
    mode.store(FORWARD, Ordering::Relaxed);
    let client = stream(fp, &session, &["--realtime"]);
    std::thread::sleep(Duration::from_secs(2));
    let held_at = Instant::now();
    mode.store(BLACKHOLE, Ordering::Relaxed);
    let (ok, text, _) = finish(client, Duration::from_secs(60));
    let ended_after = held_at.elapsed();
    assert!(!ok, "{text}");
    assert!(text.contains("Unavailable") || text.contains("UNAVAILABLE"), "{text}");
    assert!(text.contains("preprocess"), "the status names preprocess: {text}");
    assert!(ended_after < Duration::from_secs(10), "ended {ended_after:?} after the blackhole: {text}");
    println!("blackholed preprocess: the session ended {ended_after:?} later: {}", text.lines().last().unwrap_or(""));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Whether this process runs as root (mounting a small filesystem needs it).
fn is_root() -> bool {
    Command::new("id").arg("-u").output().is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "0")
}

#[test]
fn a_full_disk_stops_the_recording_in_band_and_the_session_goes_on() {
    let _serial = serial();
    if !is_root() {
        // The only unprivileged way to a full disk would be filling the machine's own.
        eprintln!("SKIPPED: mounting a 256 KiB tmpfs as the data directory needs root");
        return;
    }
    let dir = scratch("faults", "disk-full");
    let session = session_file(&dir, 4);
    let data = dir.join("small");
    std::fs::create_dir_all(&data).unwrap();
    let mounted = Command::new("mount").args(["-t", "tmpfs", "-o", "size=256k", "tmpfs"]).arg(&data).status().unwrap();
    assert!(mounted.success(), "cannot mount a tmpfs on {}", data.display());
    struct Unmount(PathBuf);
    impl Drop for Unmount {
        fn drop(&mut self) {
            let _ = Command::new("umount").arg(&self.0).status();
        }
    }
    let _unmount = Unmount(data.clone());
    let (pp, mp, fp) = (free_port(), free_port(), free_port());
    let _preprocess = Service::start(&dir, "preprocess", pp, &[]);
    let _magloc = Service::start(&dir, "magloc", mp, &[]);
    // The session store (SQLite, by default in the data directory) lives beside it: this test
    // is about the recording, and the store's database and WAL alone (schema v2, the replica
    // lease) fill most of 256 KiB before the recording starts.
    let mut args = fusion_args(pp, mp, &data);
    args.extend(["--store-url".to_string(), format!("sqlite://{}/sessions.db", dir.display())]);
    let fusion = Service::start(&dir, "fusion", fp, &args);
    // 4 s of 640x480 JPEG frames are several MiB: the 256 KiB filesystem fills within the first
    // second of the recording.
    let (ok, text, _) = finish(stream(fp, &session, &["--record", "--session-id", "full"]), Duration::from_secs(120));
    assert!(ok, "a full disk must not fail the session: {text}");
    assert!(text.contains("stopped") && text.contains("goes on unrecorded"), "the in-band error: {text}");
    // The service log says why (the client is told where to look, not the host's paths' state).
    let log = fusion.log_text();
    assert!(log.contains("No space left") || log.contains("os error 28"), "the log says why: {log}");
    let summary = text.lines().find(|l| l.starts_with("sent ")).unwrap_or("");
    let why = log.lines().find(|l| l.contains("No space left") || l.contains("os error 28")).unwrap_or("");
    println!("full disk: {summary}\n  log: {why}");
}
