//! The gymwire protocol conformance suite, in the spirit of dm_env_rpc's compliance tests and
//! Gymnasium's `check_env`: one set of checks every env server must pass, whatever its language.
//! `gymwire check ADDRESS` runs it; the tests in `tests/` run it against every native env and
//! against deliberately broken servers, to show each check can fail.
//!
//! # Layout
//! - [`run`]: runs every check against a server and returns a [`Report`].
//! - `checks`: the checks, one function each, named as they print.
//! - `raw`: a byte-level codec for sending malformed messages.

mod checks;
pub mod python;
mod raw;

use std::time::{Duration, Instant};

use gymwire_bridge::{Client, ClientConfig, Handshake, OpenOptions, Session};

/// How a check ended.
#[derive(Clone, Debug, PartialEq)]
pub enum Outcome {
    /// Passed; the note says what was verified.
    Pass(String),
    /// Failed; the message says what was expected and what happened.
    Fail(String),
    /// Does not apply to this env (e.g. render on an env without render modes); says why.
    Skip(String),
}

/// One check's result.
#[derive(Clone, Debug)]
pub struct CheckResult {
    /// Check name, e.g. `step_before_reset`.
    pub name: &'static str,
    /// Its outcome.
    pub outcome: Outcome,
    /// Wall time it took.
    pub elapsed: Duration,
}

/// All results of one run.
#[derive(Clone, Debug, Default)]
pub struct Report {
    /// In run order.
    pub checks: Vec<CheckResult>,
}

impl Report {
    /// No check failed.
    pub fn passed(&self) -> bool {
        self.checks.iter().all(|c| !matches!(c.outcome, Outcome::Fail(_)))
    }

    /// The failed checks.
    pub fn failures(&self) -> Vec<&CheckResult> {
        self.checks.iter().filter(|c| matches!(c.outcome, Outcome::Fail(_))).collect()
    }

    /// The outcome of the check named `name`.
    pub fn outcome(&self, name: &str) -> Option<&Outcome> {
        self.checks.iter().find(|c| c.name == name).map(|c| &c.outcome)
    }

    /// One line per check: `PASS name  (12 ms)  note`, then a summary line
    /// `N passed, N failed, N skipped`.
    pub fn table(&self) -> String {
        let mut s = String::new();
        let w = self.checks.iter().map(|c| c.name.len()).max().unwrap_or(0);
        let (mut p, mut f, mut k) = (0, 0, 0);
        for c in &self.checks {
            let (tag, note) = match &c.outcome {
                Outcome::Pass(n) => {
                    p += 1;
                    ("PASS", n)
                }
                Outcome::Fail(n) => {
                    f += 1;
                    ("FAIL", n)
                }
                Outcome::Skip(n) => {
                    k += 1;
                    ("SKIP", n)
                }
            };
            s.push_str(&format!("{tag}  {:<w$}  {:>7.1} ms  {note}\n", c.name, c.elapsed.as_secs_f64() * 1e3));
        }
        s.push_str(&format!("{p} passed, {f} failed, {k} skipped\n"));
        s
    }
}

/// What to check.
#[derive(Clone, Debug)]
pub struct SuiteOptions {
    /// The env to check; empty for the server's default.
    pub env_id: String,
    /// Seed used for every seeded reset.
    pub seed: u64,
    /// Deadline of each call.
    pub timeout: Duration,
    /// Run only checks whose name contains this.
    pub filter: Option<String>,
}

impl Default for SuiteOptions {
    fn default() -> Self {
        SuiteOptions { env_id: String::new(), seed: 1234, timeout: Duration::from_secs(30), filter: None }
    }
}

/// What every check gets: a connected client, the handshake, the options.
pub(crate) struct Ctx {
    pub(crate) address: String,
    pub(crate) client: Client,
    pub(crate) hs: Handshake,
    pub(crate) opts: SuiteOptions,
}

impl Ctx {
    pub(crate) async fn session(&self) -> Result<Session, String> {
        self.open(OpenOptions::env(self.hs.spec.id.clone())).await
    }

    pub(crate) async fn open(&self, o: OpenOptions) -> Result<Session, String> {
        self.client.open(&o).await.map_err(|e| format!("opening a session failed: {e}"))
    }
}

/// Connects to `address` (`HOST:PORT`, `grpc://HOST:PORT` or `grpcs://HOST:PORT`, with TLS and
/// token from `GYMWIRE_TLS_*`/`GYMWIRE_TOKEN[_FILE]`) and runs every check. Connection
/// or handshake failures are reported as a failed `connect` check rather than an error, so the
/// caller always gets a table.
pub async fn run(address: &str, opts: SuiteOptions) -> Report {
    let mut report = Report::default();
    let t0 = Instant::now();
    let connected = match ClientConfig::default().with_timeout(opts.timeout).with_env_auth() {
        Ok(config) => Client::connect(address, config).await,
        Err(e) => Err(e),
    };
    let client = match connected {
        Ok(c) => c,
        Err(e) => {
            report.checks.push(CheckResult {
                name: "connect",
                outcome: Outcome::Fail(e.to_string()),
                elapsed: t0.elapsed(),
            });
            return report;
        }
    };
    let hs = match client.handshake(&opts.env_id).await {
        Ok(h) => h,
        Err(e) => {
            report.checks.push(CheckResult {
                name: "connect",
                outcome: Outcome::Fail(format!("handshake failed: {e}")),
                elapsed: t0.elapsed(),
            });
            return report;
        }
    };
    let ctx = Ctx { address: address.to_string(), client, hs, opts };
    for (name, check) in checks::ALL {
        if let Some(f) = &ctx.opts.filter
            && !name.contains(f.as_str())
        {
            continue;
        }
        let t = Instant::now();
        // A generous bound per check: a hung server fails the check instead of hanging the run.
        let outcome = match tokio::time::timeout(ctx.opts.timeout * 4, check(&ctx)).await {
            Ok(Ok(o)) => o,
            Ok(Err(msg)) => Outcome::Fail(msg),
            Err(_) => Outcome::Fail(format!("no result within {:?}", ctx.opts.timeout * 4)),
        };
        report.checks.push(CheckResult { name, outcome, elapsed: t.elapsed() });
    }
    report
}
