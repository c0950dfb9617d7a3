//! The `gymwire` binary across processes: `serve` in one, `check` and `bench` in another, as the
//! README tells users to run them (with tiny budgets).

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_gymwire");

/// Kills the child on drop, so a failing test leaves no server behind.
struct Server {
    child: Child,
    address: String,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn serve(env_id: &str, extra: &[&str]) -> Server {
    serve_printing(env_id, extra, 1).0
}

/// `gymwire serve` with `extra` flags; waits for the first `lines` lines it prints (one per
/// address it serves) and returns each line's address.
fn serve_printing(env_id: &str, extra: &[&str], lines: usize) -> (Server, Vec<String>) {
    let mut child = Command::new(BIN)
        .args(["serve", env_id, "--listen", "127.0.0.1:0"])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("spawn gymwire serve");
    let stdout = child.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let mut addresses = Vec::new();
    for _ in 0..lines {
        let line = rx.recv_timeout(Duration::from_secs(30)).expect("the server printed its address in time");
        addresses.push(line.trim().rsplit(' ').next().unwrap().to_string());
    }
    assert!(addresses[0].starts_with("grpc://127.0.0.1:"), "{addresses:?}");
    (Server { child, address: addresses[0].clone() }, addresses)
}

/// Runs the binary with a deadline; returns its output.
fn run(args: &[&str], limit: Duration) -> Output {
    let mut child = Command::new(BIN).args(args).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let deadline = Instant::now() + limit;
    while child.try_wait().unwrap().is_none() {
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("gymwire {args:?} did not finish within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

#[test]
fn serve_then_check_in_another_process_prints_an_all_pass_table_and_stops_on_sigterm() {
    let mut server = serve("PointMass-v0", &[]);
    let out = run(&["check", &server.address], Duration::from_secs(120));
    let t = text(&out);
    assert!(out.status.success(), "{t}");
    assert!(t.contains("20 passed, 0 failed, 0 skipped"), "{t}");
    assert_eq!(t.lines().filter(|l| l.starts_with("PASS")).count(), 20, "{t}");
    // SIGTERM stops it gracefully with exit status 0.
    let pid = server.child.id().to_string();
    assert!(Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
    let deadline = Instant::now() + Duration::from_secs(20);
    let status = loop {
        if let Some(s) = server.child.try_wait().unwrap() {
            break s;
        }
        assert!(Instant::now() < deadline, "server did not stop after SIGTERM");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "{status}");
}

#[test]
fn the_readme_main_job_passes_every_check_in_process() {
    let out = run(&["check", "local:Nav2D-v0"], Duration::from_secs(120));
    let t = text(&out);
    assert!(out.status.success(), "{t}");
    assert!(
        t.contains("in-process server on grpc://127.0.0.1:") && t.contains("20 passed, 0 failed, 0 skipped"),
        "{t}"
    );
    let out = run(&["check", "local:Nav2D-v0", "--filter", "rollout"], Duration::from_secs(60));
    assert!(text(&out).contains("1 passed, 0 failed, 0 skipped"), "{}", text(&out));
}

#[test]
fn check_against_nothing_fails_with_nonzero_exit() {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let out = run(&["check", &format!("grpc://127.0.0.1:{port}"), "--timeout", "2"], Duration::from_secs(60));
    assert!(!out.status.success());
    assert!(text(&out).contains("FAIL  connect"), "{}", text(&out));
}

#[test]
fn bad_inputs_are_clear_errors() {
    let out = run(&["serve", "NoSuchEnv-v0", "--listen", "127.0.0.1:0"], Duration::from_secs(30));
    assert!(!out.status.success());
    assert!(
        text(&out).contains("unknown env id \"NoSuchEnv-v0\"; available: PointMass-v0, Nav2D-v0"),
        "{}",
        text(&out)
    );
    let out = run(&["check", "127.0.0.1:50051"], Duration::from_secs(30));
    assert!(!out.status.success());
    assert!(
        text(&out).contains(
            "expected grpc://HOST:PORT, grpcs://HOST:PORT (TLS), tcp://HOST:PORT, tls://HOST:PORT or unix:PATH"
        ),
        "{}",
        text(&out)
    );
    let out = run(&["bench", "local:PointMass-v0", "--rollouts", "0"], Duration::from_secs(30));
    assert!(!out.status.success());
    assert!(text(&out).contains("--rollouts"), "{}", text(&out));
    let out = run(&["envs"], Duration::from_secs(30));
    assert_eq!(String::from_utf8_lossy(&out.stdout), "PointMass-v0\nNav2D-v0\n");
}

#[test]
fn bench_runs_with_a_tiny_budget_and_reports_every_measurement() {
    let server = serve("Nav2D-v0", &["--num-envs", "1"]);
    let out = run(
        &["bench", &server.address, "--steps", "200", "--rollouts", "20", "--batch", "1,8", "--json"],
        Duration::from_secs(120),
    );
    let t = text(&out);
    assert!(out.status.success(), "{t}");
    let last = String::from_utf8_lossy(&out.stdout).lines().last().unwrap().to_string();
    let j: serde_json::Value = serde_json::from_str(&last).expect("last line is JSON");
    let names: Vec<String> =
        j["rows"].as_array().unwrap().iter().map(|r| r["name"].as_str().unwrap().to_string()).collect();
    for want in [
        "in-process step",
        "raw TCP ping-pong",
        "gRPC session stream step",
        "gRPC unary step",
        "N = 1",
        "N = 8",
        "server-side rollout, T = 100",
    ] {
        assert!(names.iter().any(|n| n.contains(want)), "missing {want}: {names:?}");
    }
    for r in j["rows"].as_array().unwrap() {
        assert!(r["p50_us"].as_f64().unwrap() > 0.0, "{r}");
    }
}

#[test]
fn the_simulated_robot_serves_over_mutual_tls_and_its_estop_latches_until_rearmed() {
    let pki = std::env::temp_dir().join(format!("gymwire-cli-pki-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&pki);
    let p = |f: &str| pki.join(f).to_string_lossy().into_owned();
    let out = run(&["tls", "init", &p("")], Duration::from_secs(30));
    assert!(out.status.success(), "{}", text(&out));
    let again = run(&["tls", "init", &p("")], Duration::from_secs(30));
    assert!(!again.status.success() && text(&again).contains("does not overwrite"), "{}", text(&again));

    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/robot.toml");
    let mut child = Command::new(BIN)
        .args(["robot", "serve", "--config", config, "--listen", "127.0.0.1:0"])
        .args(["--tls-cert", &p("server.pem"), "--tls-key", &p("server.key"), "--tls-client-ca", &p("ca.pem")])
        .args(["--token-file", &p("token")])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let server = Server { address: line.trim().rsplit(' ').next().unwrap().to_string(), child };
    assert!(server.address.starts_with("grpcs://127.0.0.1:"), "{line}");

    let robot = |args: &[&str], with_token: bool| {
        let mut c = Command::new(BIN);
        c.arg("robot").args(args).arg(&server.address);
        c.env("GYMWIRE_TLS_CA", p("ca.pem"))
            .env("GYMWIRE_TLS_CERT", p("client.pem"))
            .env("GYMWIRE_TLS_KEY", p("client.key"));
        c.env_remove("GYMWIRE_TOKEN");
        if with_token {
            c.env("GYMWIRE_TOKEN_FILE", p("token"));
        } else {
            c.env_remove("GYMWIRE_TOKEN_FILE");
        }
        c.output().unwrap()
    };
    let out = robot(&["estop"], false);
    assert!(!out.status.success() && text(&out).contains("bearer token"), "{}", text(&out));
    let out = robot(&["status"], true);
    assert!(out.status.success() && text(&out).contains("e-stop         armed"), "{}", text(&out));
    let out = robot(&["estop"], true);
    assert!(out.status.success() && text(&out).contains("e-stop latched"), "{}", text(&out));
    let out = robot(&["status", "--json"], true);
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!((j["mode"].as_str(), j["estop_latched"].as_bool()), (Some("safe"), Some(true)), "{j}");
    assert_eq!(j["events"]["estops"], 1);
    let out = robot(&["rearm"], true);
    assert!(out.status.success(), "{}", text(&out));
    let out = robot(&["status", "--json"], true);
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(j["estop_latched"].as_bool(), Some(false), "{j}");
    drop(server);

    // Plaintext beyond loopback is refused, before anything starts.
    let out = run(&["serve", "PointMass-v0", "--listen", "0.0.0.0:0"], Duration::from_secs(30));
    assert!(!out.status.success() && text(&out).contains("--insecure"), "{}", text(&out));
    let out = run(&["robot", "serve", "--config", config, "--listen", "0.0.0.0:0"], Duration::from_secs(30));
    assert!(!out.status.success() && text(&out).contains("--insecure"), "{}", text(&out));
    let _ = std::fs::remove_dir_all(&pki);
}

/// A free loopback TCP port for a zenoh endpoint (zenoh does not report the port it picks for
/// `:0`; the small race with another process taking it is accepted in a test).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// Starts `gymwire ARGS` and waits for a stdout line starting with `prefix`; returns the child
/// (killed on drop) and that line's last word.
fn start(args: &[&str], prefix: &str) -> Server {
    let mut child = Command::new(BIN).args(args).stdout(Stdio::piped()).stderr(Stdio::inherit()).spawn().unwrap();
    let stdout = child.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    let want = prefix.to_string();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if line.starts_with(&want) {
                let _ = tx.send(line);
            }
        }
    });
    let line = rx
        .recv_timeout(Duration::from_secs(30))
        .unwrap_or_else(|_| panic!("gymwire {args:?} printed no {prefix:?} line"));
    Server { address: line.rsplit(' ').next().unwrap().to_string(), child }
}

#[test]
fn zenoh_workers_and_both_bridges_pass_the_conformance_suite() {
    // A native env as a zenoh worker, checked over zenoh.
    let port = free_port();
    let listen = format!("tcp/127.0.0.1:{port}");
    let worker = start(
        &["serve", "PointMass-v0", "--zenoh", "--namespace", "cli", "--worker-id", "w1", "--zenoh-listen", &listen],
        "gymwire: serving on zenoh:",
    );
    assert_eq!(worker.address, "zenoh:gymwire/cli/PointMass-v0/w1");
    let out = run(&["check", "zenoh:gymwire/cli/**", "--connect", &listen], Duration::from_secs(120));
    let t = text(&out);
    assert!(out.status.success() && t.contains("20 passed, 0 failed, 0 skipped"), "{t}");
    assert!(t.contains("zenoh:gymwire/cli/PointMass-v0/w1 (through an in-process bridge"), "{t}");

    // No worker under a key: a clear failure, not a hang.
    let out = run(&["check", "zenoh:gymwire/nobody/**", "--connect", &listen], Duration::from_secs(60));
    assert!(!out.status.success() && text(&out).contains("no gymwire worker"), "{}", text(&out));

    // A gRPC-only server put on zenoh, then that worker offered back over gRPC.
    let grpc = serve("Nav2D-v0", &[]);
    let port2 = free_port();
    let listen2 = format!("tcp/127.0.0.1:{port2}");
    let to_zenoh = start(
        &[
            "bridge",
            "--from",
            &grpc.address,
            "--to",
            "zenoh:gymwire/cli2",
            "--worker-id",
            "b1",
            "--zenoh-listen",
            &listen2,
        ],
        "gymwire: serving on zenoh:",
    );
    assert_eq!(to_zenoh.address, "zenoh:gymwire/cli2/Nav2D-v0/b1");
    let back = start(
        &["bridge", "--from", "zenoh:gymwire/cli2/**", "--connect", &listen2, "--listen", "127.0.0.1:0"],
        "gymwire: bridging",
    );
    let out = run(&["check", &back.address], Duration::from_secs(120));
    let t = text(&out);
    assert!(out.status.success() && t.contains("20 passed, 0 failed, 0 skipped"), "{t}");

    // Bad bridge arguments say what is expected.
    let out = run(&["bridge", "--from", &grpc.address, "--to", "zenoh:elsewhere"], Duration::from_secs(30));
    assert!(!out.status.success() && text(&out).contains("zenoh:gymwire/<namespace>"), "{}", text(&out));
}

#[test]
fn one_server_passes_the_conformance_suite_over_grpc_and_both_framed_sockets() {
    let dir = std::env::temp_dir().join(format!("gymwire-cli-framed-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let sock = dir.join("env.sock");
    let unix = format!("unix:{}", sock.display());
    let (server, addresses) = serve_printing("Nav2D-v0", &["--framed", "tcp://127.0.0.1:0", "--framed", &unix], 3);
    assert!(addresses[1].starts_with("tcp://127.0.0.1:") && addresses[2] == unix, "{addresses:?}");
    for a in &addresses {
        let out = run(&["check", a], Duration::from_secs(120));
        assert!(out.status.success(), "{a}: {}", text(&out));
        assert!(text(&out).contains(" 0 failed, 0 skipped"), "{a}: {}", text(&out));
    }
    drop(server);
}
