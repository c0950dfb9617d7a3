//! Several hosts and one agent: a zenoh router, three worker hosts (Rust-native servers and
//! the Python MuJoCo server), and the agent, each in a network namespace of its own on one
//! bridge (as root; CI runs as root). A `gcl optimize` run over the worker pool survives one
//! worker host killed mid-run and another's link cut for longer than zenoh's lease: it
//! finishes with every sample, none duplicated. Then the agent runs GCL's policy step on the
//! Python MuJoCo worker across the same router.
//!
//! Where network namespaces cannot be made (not root, no `ip`), the same hosts run as process
//! groups on loopback: a killed host is its processes killed, a cut link is its processes
//! stopped (SIGSTOP) and continued. The test says which it ran.
//!
//! Namespaces and processes are removed on drop, so a failing assertion leaves nothing behind.

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{Receiver, channel};
use std::time::{Duration, Instant};

const HOSTS: [&str; 5] = ["r", "w1", "w2", "w3", "a"];

/// The hosts: network namespaces on a bridge, or process groups on loopback.
struct Hosts {
    /// Namespace names are `<prefix><host>`; `None` on loopback.
    prefix: Option<String>,
    subnet: u32,
    children: Vec<(String, Child)>,
}

fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip").args(args).output().map_err(|e| format!("ip {}: {e}", args.join(" ")))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!("ip {}: {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim()))
    }
}

impl Hosts {
    fn new() -> Hosts {
        let pid = std::process::id();
        let prefix = format!("gw{}", pid % 100_000);
        let subnet = 20 + pid % 200;
        let mut h = Hosts { prefix: Some(prefix.clone()), subnet, children: Vec::new() };
        match h.make_namespaces(&prefix) {
            Ok(()) => eprintln!("multihost: network namespaces {prefix}*, 10.213.{subnet}.0/24"),
            Err(e) => {
                h.remove_namespaces();
                h.prefix = None;
                eprintln!("multihost: no network namespaces ({e}); running the hosts on loopback");
            }
        }
        h
    }

    fn make_namespaces(&self, prefix: &str) -> Result<(), String> {
        let br = format!("{prefix}br");
        ip(&["netns", "add", &br])?;
        ip(&["-n", &br, "link", "add", "br0", "type", "bridge"])?;
        ip(&["-n", &br, "link", "set", "br0", "up"])?;
        for (i, host) in HOSTS.iter().enumerate() {
            let ns = format!("{prefix}{host}");
            let port = format!("p{host}");
            ip(&["netns", "add", &ns])?;
            ip(&["link", "add", "eth0", "netns", &ns, "type", "veth", "peer", "name", &port, "netns", &br])?;
            ip(&["-n", &br, "link", "set", &port, "master", "br0"])?;
            ip(&["-n", &br, "link", "set", &port, "up"])?;
            ip(&["-n", &ns, "addr", "add", &format!("10.213.{}.{}/24", self.subnet, i + 1), "dev", "eth0"])?;
            ip(&["-n", &ns, "link", "set", "eth0", "up"])?;
            ip(&["-n", &ns, "link", "set", "lo", "up"])?;
        }
        Ok(())
    }

    fn remove_namespaces(&self) {
        let Some(prefix) = &self.prefix else { return };
        for host in HOSTS.iter().chain(&["br"]) {
            let ns = format!("{prefix}{host}");
            self.kill_namespace(&ns);
            let _ = ip(&["netns", "del", &ns]);
        }
    }

    fn kill_namespace(&self, ns: &str) {
        if let Ok(out) = Command::new("ip").args(["netns", "pids", ns]).output() {
            for pid in String::from_utf8_lossy(&out.stdout).split_whitespace() {
                let _ = Command::new("kill").args(["-9", pid]).stderr(Stdio::null()).status();
            }
        }
    }

    /// The host's address as others reach it.
    fn addr(&self, host: &str) -> String {
        match &self.prefix {
            Some(_) => {
                let i = HOSTS.iter().position(|h| *h == host).unwrap();
                format!("10.213.{}.{}", self.subnet, i + 1)
            }
            None => "127.0.0.1".into(),
        }
    }

    /// Starts `program args` on `host`, stdout and stderr piped.
    fn spawn(&mut self, host: &str, program: &PathBuf, args: &[&str], env: &[(&str, &str)]) -> usize {
        let mut cmd = match &self.prefix {
            Some(p) => {
                let mut c = Command::new("ip");
                c.args(["netns", "exec", &format!("{p}{host}")]).arg(program);
                c
            }
            None => Command::new(program),
        };
        cmd.args(args).stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped());
        for (k, v) in env {
            cmd.env(k, v);
        }
        let child = cmd.spawn().unwrap_or_else(|e| panic!("starting {} on {host}: {e}", program.display()));
        self.children.push((host.to_string(), child));
        self.children.len() - 1
    }

    /// Every line of child `i`'s stdout and stderr, as they come.
    fn lines(&mut self, i: usize) -> Receiver<String> {
        let (tx, rx) = channel();
        let child = &mut self.children[i].1;
        let out = child.stdout.take().unwrap();
        let err = child.stderr.take().unwrap();
        let tx2 = tx.clone();
        std::thread::spawn(move || BufReader::new(out).lines().map_while(Result::ok).for_each(|l| drop(tx.send(l))));
        std::thread::spawn(move || BufReader::new(err).lines().map_while(Result::ok).for_each(|l| drop(tx2.send(l))));
        rx
    }

    /// Kills every process of `host`, as a host that loses power.
    fn kill_host(&mut self, host: &str) {
        match &self.prefix {
            Some(p) => self.kill_namespace(&format!("{p}{host}")),
            None => {
                for (h, c) in &mut self.children {
                    if h == host {
                        let _ = c.kill();
                    }
                }
            }
        }
    }

    /// Cuts `host`'s link (`up = false`) or restores it.
    fn link(&mut self, host: &str, up: bool) {
        match &self.prefix {
            Some(p) => {
                ip(&["-n", &format!("{p}br"), "link", "set", &format!("p{host}"), if up { "up" } else { "down" }])
                    .unwrap()
            }
            None => {
                for (h, c) in &self.children {
                    if h == host {
                        let sig = if up { "-CONT" } else { "-STOP" };
                        let _ = Command::new("kill").args([sig, &c.id().to_string()]).status();
                    }
                }
            }
        }
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for (_, c) in &mut self.children {
            let _ = Command::new("kill").args(["-CONT", &c.id().to_string()]).stderr(Stdio::null()).status();
            let _ = c.kill();
            let _ = c.wait();
        }
        self.remove_namespaces();
    }
}

/// Waits for a line containing `what`, returning every line seen up to it.
fn wait_for(rx: &Receiver<String>, what: &str, timeout: Duration, seen: &mut Vec<String>) {
    let deadline = Instant::now() + timeout;
    while let Some(left) = deadline.checked_duration_since(Instant::now()) {
        match rx.recv_timeout(left) {
            Ok(l) => {
                let hit = l.contains(what);
                seen.push(l);
                if hit {
                    return;
                }
            }
            Err(_) => break,
        }
    }
    panic!("no line with {what:?} within {timeout:?}; seen:\n{}", seen.join("\n"));
}

/// The `--json` summary `gcl` prints last (with the pool's totals), once it comes.
fn summary_of(rx: &Receiver<String>, seen: &mut Vec<String>) -> serde_json::Value {
    wait_for(rx, "\"pool\"", Duration::from_secs(180), seen);
    serde_json::from_str(seen.last().unwrap()).unwrap()
}

/// `gymwire`, built beside `gcl` by the workspace's test build.
fn gymwire_bin() -> PathBuf {
    let p = PathBuf::from(env!("CARGO_BIN_EXE_gcl")).with_file_name("gymwire");
    assert!(
        p.exists(),
        "{} not found: build it first (cargo build --bin gymwire, or cargo test --workspace)",
        p.display()
    );
    p
}

#[test]
fn a_pool_over_hosts_survives_a_dead_host_and_a_cut_link() {
    let gymwire = gymwire_bin();
    let gcl = PathBuf::from(env!("CARGO_BIN_EXE_gcl"));
    let serve_py = gymwire_conformance::python::venv_bin("gymwire-serve");
    let mut hosts = Hosts::new();
    let router_port = if hosts.prefix.is_some() {
        7447
    } else {
        std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
    };
    let router = format!("tcp/{}:{router_port}", hosts.addr("r"));

    let r = hosts.spawn("r", &gymwire, &["router", "--listen", &router], &[]);
    let r_lines = hosts.lines(r);
    wait_for(&r_lines, "gymwire: zenoh router on", Duration::from_secs(30), &mut Vec::new());

    // Workers join as zenoh clients of the router: every route goes through it, and nothing
    // listens on the hosts (no gossip of other interfaces' addresses).
    let client = ["--connect", router.as_str(), "--zenoh-mode", "client", "--namespace", "mh"];
    let mut ready = Vec::new();
    for w in ["w1", "w2", "w3"] {
        let mut args = vec!["serve", "PointMass-v0", "--zenoh", "--worker-id", w, "--step-delay-ms", "5"];
        args.extend(client);
        let i = hosts.spawn(w, &gymwire, &args, &[]);
        ready.push((hosts.lines(i), format!("zenoh:gymwire/mh/PointMass-v0/{w}")));
    }
    let mut py_args = vec!["gymwire/Reacher3Link-v0", "--transport", "zenoh", "--worker-id", "py3"];
    py_args.extend(client);
    let py = hosts.spawn("w3", &serve_py, &py_args, &[("MUJOCO_GL", "egl")]);
    ready.push((hosts.lines(py), "zenoh:gymwire/mh/gymwire~Reacher3Link-v0/py3".into()));
    for (rx, key) in &ready {
        wait_for(rx, key, Duration::from_secs(60), &mut Vec::new());
    }

    // The agent: 10 iterations of 4 conditions × 3 samples, a rollout taking ~0.5 s.
    let env = [("GYMWIRE_ZENOH_CONNECT", router.as_str()), ("GYMWIRE_ZENOH_MODE", "client")];
    let (iterations, samples) = (10u64, 3u64);
    let it = iterations.to_string();
    let agent_args = [
        "optimize",
        "--env",
        "zenoh:gymwire/mh/**",
        "--env-id",
        "PointMass-v0",
        "--iterations",
        &it,
        "--samples",
        "3",
        "--json",
    ];
    let a = hosts.spawn("a", &gcl, &agent_args, &env);
    let a_lines = hosts.lines(a);
    let mut seen = Vec::new();
    wait_for(&a_lines, "iter   1", Duration::from_secs(120), &mut seen);
    hosts.kill_host("w1");
    wait_for(&a_lines, "iter   3", Duration::from_secs(120), &mut seen);
    // Longer than zenoh's lease (10 s): the router drops w2, then w2 comes back.
    hosts.link("w2", false);
    std::thread::sleep(Duration::from_secs(13));
    hosts.link("w2", true);
    let summary = summary_of(&a_lines, &mut seen);
    let status = hosts.children[a].1.wait().unwrap();
    let log = seen.join("\n");
    assert!(status.success(), "{log}");
    assert_eq!(summary["iterations"], iterations, "{log}");
    let m = summary["conditions"].as_array().unwrap().len() as u64;
    let pool = &summary["pool"];
    // Per condition: one probe for the initial controllers, the samples of every iteration and
    // of the noisy evaluation, one rollout of the means. Each kept exactly once.
    assert_eq!(pool["rollouts"].as_u64().unwrap(), m * (1 + iterations * samples + samples + 1), "{log}");
    assert!(pool["redispatched"].as_u64().unwrap() >= 1, "the dead host's and the cut host's rollouts moved: {log}");
    let per_worker = pool["per_worker"].as_array().unwrap();
    for w in ["w1", "w2", "w3"] {
        assert!(
            per_worker
                .iter()
                .any(|p| p["worker"].as_str().unwrap().ends_with(w) && p["rollouts"].as_u64().unwrap() > 0),
            "{w} ran rollouts: {pool}"
        );
    }
    assert!(log.contains("PointMass-v0/w1 left"), "the pool saw w1 go: {log}");
    let (w2_left, w2_back) = (log.find("PointMass-v0/w2 left"), log.rfind("PointMass-v0/w2 joined"));
    assert!(w2_left.is_some() && w2_back > w2_left, "w2 left when its link was cut and came back: {log}");
    for l in seen.iter().filter(|l| l.starts_with("gcl: ")) {
        eprintln!("multihost: {l}");
    }
    eprintln!("multihost: {pool}");

    // The Python MuJoCo worker on w3 answers the agent across the router: GCL's policy step on
    // the 3-link reacher, one iteration.
    let mj_args = [
        "optimize",
        "--env",
        "zenoh:gymwire/mh/gymwire~Reacher3Link-v0/*",
        "--iterations",
        "1",
        "--samples",
        "2",
        "--json",
    ];
    let b = hosts.spawn("a", &gcl, &mj_args, &env);
    let mut seen = Vec::new();
    let summary = summary_of(&hosts.lines(b), &mut seen);
    assert_eq!(summary["env_id"], "gymwire/Reacher3Link-v0", "{}", seen.join("\n"));
    assert!(summary["pool"]["per_worker"][0]["worker"].as_str().unwrap().ends_with("/py3"), "{}", seen.join("\n"));
}
