//! What the real-process tests (`faults.rs`, `balance.rs`) share: scratch directories, free
//! loopback ports, the `capsule` binary, and a service process (`capsule serve NAME`) with its
//! gRPC and metrics ports, its log, and SIGKILL when dropped.
// Each test binary uses its own part of this module.
#![allow(dead_code, clippy::unwrap_used)]

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A fresh directory `capsule-<suite>-<name>-<pid>` under the system's temporary directory.
pub fn scratch(suite: &str, name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("capsule-{suite}-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

pub fn capsule() -> PathBuf {
    assert_cmd::cargo::cargo_bin("capsule")
}

pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

pub fn models_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models")
}

pub fn url(port: u16) -> String {
    format!("http://127.0.0.1:{port}")
}

/// A service process with a metrics port, killed (SIGKILL) when dropped.
pub struct Service {
    child: Child,
    pub port: u16,
    pub metrics: u16,
    log: PathBuf,
}

impl Service {
    /// `capsule serve NAME` on `port` (and a free metrics port), logging into `dir`; returns once
    /// both ports listen (at most 60 s).
    pub fn start(dir: &Path, name: &str, port: u16, extra: &[String]) -> Self {
        let metrics = free_port();
        let log = dir.join(format!("{name}-{port}-{metrics}.log"));
        let file = std::fs::File::create(&log).unwrap();
        let child = Command::new(capsule())
            .args(["serve", name, "--grpc-addr", &format!("127.0.0.1:{port}")])
            .args(["--metrics-addr", &format!("127.0.0.1:{metrics}")])
            .args(extra)
            .env("RUST_LOG", "info")
            .stdout(Stdio::null())
            .stderr(file)
            .spawn()
            .unwrap();
        let me = Self { child, port, metrics, log };
        let until = Instant::now() + Duration::from_secs(60);
        for p in [port, metrics] {
            let addr = SocketAddr::from(([127, 0, 0, 1], p));
            while TcpStream::connect_timeout(&addr, Duration::from_millis(200)).is_err() {
                assert!(Instant::now() < until, "{name} did not listen on {p}: {}", me.log_text());
                std::thread::sleep(Duration::from_millis(50));
            }
        }
        me
    }

    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// The value of the metric line starting with `series` (name and labels), 0 when absent.
    pub fn metric(&self, series: &str) -> f64 {
        let mut s = TcpStream::connect(("127.0.0.1", self.metrics)).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        write!(s, "GET /metrics HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n").unwrap();
        let mut text = String::new();
        s.read_to_string(&mut text).unwrap();
        text.lines()
            .filter(|l| !l.starts_with('#'))
            .find_map(|l| l.strip_prefix(series).and_then(|rest| rest.trim().parse::<f64>().ok()))
            .unwrap_or(0.0)
    }

    /// `kill -9`.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Service {
    fn drop(&mut self) {
        self.kill();
    }
}
