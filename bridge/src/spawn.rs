//! `spawn:ENV_ID`: a Python server (`gymwire-serve`) started for the caller, on a free loopback
//! port, and stopped when the caller is done with it: on drop, and in any case when the caller's
//! process ends (the server watches its stdin, a pipe from the caller: `--stop-on-stdin-eof`).
//!
//! The MuJoCo tasks live in the Python package; an experiment that names `spawn:gymwire/PegInsertion-v0`
//! gets its own server for its duration instead of asking the user to start one. The program is
//! found in this order: `$GYMWIRE_SERVE`; `.venv/bin/gymwire-serve` in the working directory or
//! any folder above it, or above the running executable (so `target/release/gcl` finds the
//! project's virtual environment); `gymwire-serve` on `PATH`.

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::error::BridgeError;

/// How to start the server.
#[derive(Clone, Debug)]
pub struct SpawnOptions {
    /// The `gymwire-serve` program; `None` searches (see the module docs).
    pub program: Option<PathBuf>,
    /// `--max-num-envs`: most env instances one session may open (`None`: the server's default).
    pub max_num_envs: Option<u32>,
    /// How long to wait for the server to print its address (the first import of MuJoCo is slow).
    pub startup_timeout: Duration,
}

impl Default for SpawnOptions {
    fn default() -> Self {
        SpawnOptions { program: None, max_num_envs: None, startup_timeout: Duration::from_secs(120) }
    }
}

/// A running `gymwire-serve`, stopped (SIGTERM, then SIGKILL after 5 s) on drop.
#[derive(Debug)]
pub struct SpawnedServer {
    child: Child,
    authority: String,
    env_id: String,
    /// Held open for the server's lifetime (see `--stop-on-stdin-eof`).
    _stdin: Option<std::process::ChildStdin>,
}

impl SpawnedServer {
    /// Starts `gymwire-serve ENV_ID --listen 127.0.0.1:0` (with `MUJOCO_GL=egl` unless set) and
    /// waits until it prints the address it listens on.
    pub fn start(env_id: &str, opts: &SpawnOptions) -> Result<SpawnedServer, BridgeError> {
        let fail = |reason: String| BridgeError::Spawn { env_id: env_id.to_string(), reason };
        let program = match &opts.program {
            Some(p) => p.clone(),
            None => find_program().ok_or_else(|| {
                fail(
                    "gymwire-serve not found: set GYMWIRE_SERVE, or create the project's virtual environment \
                      (./scripts/test.sh does; or python3 -m venv .venv && .venv/bin/pip install -e envs/python)"
                        .into(),
                )
            })?,
        };
        let mut cmd = Command::new(&program);
        // The server stops when its stdin closes, which happens when this process exits in any
        // way (a SIGKILL included), so no server outlives the experiment that started it.
        cmd.args([env_id, "--listen", "127.0.0.1:0", "--stop-on-stdin-eof"]);
        if let Some(n) = opts.max_num_envs {
            cmd.args(["--max-num-envs", &n.max(1).to_string()]);
        }
        if std::env::var_os("MUJOCO_GL").is_none() {
            cmd.env("MUJOCO_GL", "egl");
        }
        let mut child = cmd
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .map_err(|e| fail(format!("cannot run {}: {e}", program.display())))?;
        let stdout = child.stdout.take().expect("stdout is piped");
        let stdin = child.stdin.take();
        let (tx, rx) = std::sync::mpsc::channel();
        // The reader keeps draining stdout after the first line, so that a chatty server never
        // blocks on a full pipe.
        std::thread::Builder::new()
            .name("gymwire-serve-stdout".into())
            .spawn(move || {
                let mut r = BufReader::new(stdout);
                let mut line = String::new();
                let _ = r.read_line(&mut line);
                let _ = tx.send(line);
                let _ = std::io::copy(&mut r.take(u64::MAX), &mut std::io::sink());
            })
            .map_err(|e| fail(format!("cannot start a thread: {e}")))?;
        let mut server = SpawnedServer { child, authority: String::new(), env_id: env_id.to_string(), _stdin: stdin };
        let deadline = Instant::now() + opts.startup_timeout;
        let line = loop {
            match rx.recv_timeout(Duration::from_millis(100)) {
                Ok(line) => break line,
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break String::new(),
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            }
            if let Ok(Some(status)) = server.child.try_wait() {
                return Err(fail(format!(
                    "{} exited with {status} before serving (its stderr is above)",
                    program.display()
                )));
            }
            if Instant::now() >= deadline {
                return Err(fail(format!(
                    "{} printed no address within {:.0} s",
                    program.display(),
                    opts.startup_timeout.as_secs_f64()
                )));
            }
        };
        match line.trim().rsplit_once("grpc://") {
            Some((_, authority)) if authority.contains(':') => server.authority = authority.to_string(),
            _ => {
                let status = server.child.try_wait().ok().flatten();
                return Err(fail(format!(
                    "expected \"gymwire-serve: serving ENV on grpc://HOST:PORT\" as its first line, got {:?}{}",
                    line.trim(),
                    status.map(|s| format!(" (it exited with {s}; its stderr is above)")).unwrap_or_default()
                )));
            }
        }
        Ok(server)
    }

    /// `HOST:PORT` it listens on.
    pub fn authority(&self) -> &str {
        &self.authority
    }

    /// The env it serves.
    pub fn env_id(&self) -> &str {
        &self.env_id
    }

    /// Its process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Its peak resident memory so far (`VmHWM`), where `/proc` says (Linux).
    pub fn peak_rss_bytes(&self) -> Option<u64> {
        peak_rss_of(&format!("/proc/{}/status", self.child.id()))
    }
}

impl Drop for SpawnedServer {
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(Some(_))) {
            return;
        }
        // SIGTERM lets the server close its sessions; `unsafe_code` is forbidden here, so the
        // signal goes through kill(1), and SIGKILL follows where that is missing or ignored.
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status();
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline {
            if matches!(self.child.try_wait(), Ok(Some(_))) {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `VmHWM` of a `/proc/PID/status` file, in bytes.
pub fn peak_rss_of(status_path: &str) -> Option<u64> {
    let text = std::fs::read_to_string(status_path).ok()?;
    let line = text.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

fn find_program() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("GYMWIRE_SERVE") {
        return Some(PathBuf::from(p));
    }
    let venv = |dir: &Path| dir.ancestors().map(|d| d.join(".venv/bin/gymwire-serve")).find(|p| p.is_file());
    if let Some(p) = std::env::current_dir().ok().as_deref().and_then(venv) {
        return Some(p);
    }
    if let Some(p) = std::env::current_exe().ok().as_deref().and_then(Path::parent).and_then(venv) {
        return Some(p);
    }
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path).map(|d| d.join("gymwire-serve")).find(|p| p.is_file())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_program_is_a_clear_error() {
        let opts = SpawnOptions { program: Some("/nonexistent/gymwire-serve".into()), ..Default::default() };
        let e = SpawnedServer::start("gymwire/Reacher3Link-v0", &opts).unwrap_err().to_string();
        assert!(e.contains("cannot run /nonexistent/gymwire-serve"), "{e}");
    }

    #[test]
    fn a_program_that_exits_early_is_reported() {
        let opts = SpawnOptions { program: Some("false".into()), ..Default::default() };
        let e = SpawnedServer::start("X-v0", &opts).unwrap_err().to_string();
        assert!(e.contains("exited") || e.contains("expected"), "{e}");
    }

    #[test]
    fn a_program_that_prints_something_else_is_refused() {
        // `echo` prints its arguments: not an address line.
        let opts = SpawnOptions { program: Some("echo".into()), ..Default::default() };
        let e = SpawnedServer::start("X-v0", &opts).unwrap_err().to_string();
        assert!(e.contains("expected \"gymwire-serve: serving"), "{e}");
    }

    #[test]
    fn reads_the_peak_rss_of_this_process() {
        let rss = peak_rss_of("/proc/self/status");
        if std::path::Path::new("/proc/self/status").exists() {
            assert!(rss.unwrap() > 1 << 20);
        }
    }
}
