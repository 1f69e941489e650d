//! A throwaway PostgreSQL server for tests (this crate's and the fusion service's), from the
//! Debian package when it is installed (`scripts/install-postgres.sh`): `initdb` into a
//! temporary directory, `pg_ctl start` on a loopback port, stopped and removed when dropped.
//! [`Postgres::start`] returns `None`, printing `SKIPPED` and why, when it cannot start.

use std::path::{Path, PathBuf};
use std::process::Command;

/// A running throwaway server.
#[derive(Debug)]
pub struct Postgres {
    /// `postgres://capsule@127.0.0.1:PORT/postgres`.
    pub url: String,
    dir: PathBuf,
    bin: PathBuf,
    as_postgres: bool,
}

fn run(bin: &Path, as_postgres: bool, args: &[&str]) -> std::io::Result<std::process::Output> {
    if as_postgres {
        // initdb and postgres refuse to run as root.
        Command::new("runuser").arg("-u").arg("postgres").arg("--").arg(bin).args(args).output()
    } else {
        Command::new(bin).args(args).output()
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).map(|a| a.port()).unwrap_or(54329)
}

impl Postgres {
    /// Starts a server for the test `name`.
    pub fn start(name: &str) -> Option<Self> {
        let versions = std::fs::read_dir("/usr/lib/postgresql").ok()?;
        let Some(bin) = versions
            .filter_map(Result::ok)
            .map(|e| e.path().join("bin"))
            .filter(|b| b.join("initdb").exists() && b.join("pg_ctl").exists())
            .max()
        else {
            eprintln!(
                "SKIPPED the PostgreSQL part: no /usr/lib/postgresql/*/bin/initdb (run scripts/install-postgres.sh)"
            );
            return None;
        };
        let root = Command::new("id").arg("-u").output().ok().is_some_and(|o| o.stdout.starts_with(b"0\n"));
        let dir = std::env::temp_dir().join(format!("capsule-pg-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).ok()?;
        if root {
            let ok = Command::new("chown").arg("postgres:postgres").arg(&dir).status().is_ok_and(|s| s.success());
            if !ok {
                eprintln!("SKIPPED the PostgreSQL part: cannot give {} to the postgres user", dir.display());
                return None;
            }
        }
        let data = dir.join("data");
        let data_s = data.to_string_lossy().to_string();
        let out = run(
            &bin.join("initdb"),
            root,
            &["-D", &data_s, "-U", "capsule", "--auth=trust", "-E", "UTF8", "--no-sync"],
        )
        .ok()?;
        if !out.status.success() {
            eprintln!("SKIPPED the PostgreSQL part: initdb failed: {}", String::from_utf8_lossy(&out.stderr));
            return None;
        }
        let port = free_port();
        let opts = format!("-p {port} -k {} -c listen_addresses=127.0.0.1 -c fsync=off", dir.display());
        let log = dir.join("log").to_string_lossy().to_string();
        let out = run(&bin.join("pg_ctl"), root, &["-D", &data_s, "-o", &opts, "-l", &log, "-w", "start"]).ok()?;
        if !out.status.success() {
            eprintln!(
                "SKIPPED the PostgreSQL part: pg_ctl start failed: {}{}",
                String::from_utf8_lossy(&out.stderr),
                std::fs::read_to_string(&log).unwrap_or_default()
            );
            return None;
        }
        Some(Self { url: format!("postgres://capsule@127.0.0.1:{port}/postgres"), dir, bin, as_postgres: root })
    }

    /// Stops the server (fast shutdown: connections are cut).
    pub fn stop(&self) {
        let data = self.dir.join("data").to_string_lossy().to_string();
        let _ = run(&self.bin.join("pg_ctl"), self.as_postgres, &["-D", &data, "-m", "fast", "-w", "stop"]);
    }

    /// Starts it again on the same port.
    pub fn restart(&self) -> bool {
        let data = self.dir.join("data").to_string_lossy().to_string();
        let port = self.url.rsplit(':').next().and_then(|p| p.split('/').next()).unwrap_or("0").to_string();
        let opts = format!("-p {port} -k {} -c listen_addresses=127.0.0.1 -c fsync=off", self.dir.display());
        let log = self.dir.join("log").to_string_lossy().to_string();
        run(&self.bin.join("pg_ctl"), self.as_postgres, &["-D", &data, "-o", &opts, "-l", &log, "-w", "start"])
            .is_ok_and(|o| o.status.success())
    }
}

impl Drop for Postgres {
    fn drop(&mut self) {
        let data = self.dir.join("data").to_string_lossy().to_string();
        let _ = run(&self.bin.join("pg_ctl"), self.as_postgres, &["-D", &data, "-m", "immediate", "-w", "stop"]);
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}
