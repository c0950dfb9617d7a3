//! Benchmarks of the policy step's routines, for `gcl bench` and the side-by-side comparison with
//! the NumPy implementation in `scripts/bench_gcl_numpy.py`.
//!
//! One problem of the peg's size (T = 100, dX = 26, dU = 7, 5 samples of 100 steps, a GMM prior
//! over the last 20 trajectories: 2000 points of 59 dimensions, K = 50) is generated from a
//! seed, or read back from a directory written earlier ([`BenchOptions::inputs`]). Each routine
//! is timed `repeats` times on the same inputs (one warm-up first); the report gives the median
//! and the minimum, and a FLOP rate against this core's peak.
//!
//! # Files
//! [`BenchOptions::write_inputs`] writes the problem *and* this run's results so that another
//! implementation can time exactly the same problem and check its answers: `header.json` (dims,
//! scalars, and for every array its shape and file) and one raw little-endian `f64` file per
//! array, row-major (C order), e.g. `fm.f64` `[T, dX, dX+dU]`. Results are the arrays named
//! `out_*` and the `results` object of the header.
//!
//! Unlike the rest of the crate this module does file I/O (only when asked to); I/O failures are
//! [`Error::InvalidArgument`] naming the path.

use std::fmt;
use std::hint::black_box;
use std::path::{Path, PathBuf};
use std::time::Instant;

use nalgebra::{DMatrix, DVector};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde_json::{Map, Value, json};

use crate::cost::TrajCost;
use crate::dynamics::gmm::{Gmm, GmmConfig};
use crate::dynamics::{
    DynamicsFitConfig, DynamicsPriorGmm, DynamicsPriorGmmConfig, LinearGaussianDynamics, fit_dynamics,
};
use crate::error::{Error, Result};
use crate::linalg::{fm, fm_mut, mm};
use crate::policy::LinearGaussianPolicy;
use crate::sample::SampleSet;
use crate::traj_opt::lqr::{Blocks, LqrWorkspace, Marginals, backward_into, forward_into};
use crate::traj_opt::{TrajOptConfig, TrajOptLqr, kl};

/// What to run. `Default` is the peg-sized problem from seed 0, 20 repeats, a text table.
#[derive(Clone, Debug, PartialEq)]
pub struct BenchOptions {
    /// Read the problem from this directory (written by an earlier run with `write_inputs`)
    /// instead of generating it.
    pub inputs: Option<PathBuf>,
    /// Write the problem and this run's results to this directory (created if missing).
    pub write_inputs: Option<PathBuf>,
    /// Timed runs per routine (≥ 1); the report gives their median and minimum.
    pub repeats: usize,
    /// Seed of the generated problem.
    pub seed: u64,
    /// Print the report as one JSON line instead of a table (its `Display`).
    pub json: bool,
    /// EM iterations of the fixed-length EM timing (the per-iteration cost).
    pub em_iterations: usize,
}

impl Default for BenchOptions {
    fn default() -> Self {
        BenchOptions { inputs: None, write_inputs: None, repeats: 20, seed: 0, json: false, em_iterations: 10 }
    }
}

/// The timing of one routine.
#[derive(Clone, Debug, PartialEq)]
pub struct RoutineTiming {
    /// Short name, e.g. `backward`.
    pub name: String,
    /// What was timed.
    pub what: String,
    /// Median over the repeats, milliseconds.
    pub median_ms: f64,
    /// Fastest repeat, milliseconds.
    pub min_ms: f64,
    /// Timed runs.
    pub repeats: usize,
    /// Floating-point operations of one run (dense count of the algorithm, see `docs/bench.md`).
    pub flop: f64,
    /// `flop / median`, GFLOP/s.
    pub gflops: f64,
    /// Iterations inside one run (η iterations, EM iterations), where the routine iterates.
    pub iterations: Option<usize>,
}

/// This machine's core, as far as `/proc/cpuinfo` tells.
#[derive(Clone, Debug, PartialEq)]
pub struct MachineInfo {
    /// `model name`.
    pub cpu_model: String,
    /// Nominal clock from `cpu MHz` (under a hypervisor usually the TSC rate), GHz.
    pub ghz: f64,
    /// Widest vector FMA the core has: `avx512f+fma`, `avx2+fma` or `none`.
    pub isa: String,
    /// Peak f64 FLOP/cycle of one core at that width, assuming two FMA ports (2 × lanes × 2).
    pub flop_per_cycle: f64,
    /// `ghz × flop_per_cycle`.
    pub peak_gflops: f64,
    /// Rate of one large product (`[256, 256] × [256, 256]`) through faer (the products of the
    /// timed routines), the best this build's GEMM reaches, GFLOP/s.
    pub gemm_gflops: f64,
}

/// Everything one run measured. `Display` prints a table, or the JSON line when the options
/// asked for JSON.
#[derive(Clone, Debug, PartialEq)]
pub struct BenchReport {
    /// (T, dX, dU).
    pub dims: (usize, usize, usize),
    /// Samples of the dynamics fit.
    pub samples: usize,
    /// Points (rows) the GMM is fitted to, and their dimension.
    pub gmm_points: (usize, usize),
    /// Clusters of the GMM.
    pub clusters: usize,
    /// η the search ended at, its KL and the target ε_tot.
    pub eta: f64,
    /// `KL(p ‖ p̂)` of the searched policy.
    pub kl: f64,
    /// ε_tot.
    pub kl_target: f64,
    /// One entry per routine.
    pub routines: Vec<RoutineTiming>,
    /// The core.
    pub machine: MachineInfo,
    /// Worker threads (always 1: nothing here spawns threads; faer runs with `Par::Seq` and is built
    /// without rayon, matrixmultiply without its threading feature).
    pub threads: usize,
    json: bool,
}

impl BenchReport {
    /// The report as one line of JSON.
    pub fn to_json(&self) -> String {
        self.to_value().to_string()
    }

    fn to_value(&self) -> Value {
        let routines: Vec<Value> = self
            .routines
            .iter()
            .map(|r| {
                json!({
                    "name": r.name, "what": r.what, "median_ms": r.median_ms, "min_ms": r.min_ms,
                    "repeats": r.repeats, "flop": r.flop, "gflops": r.gflops, "iterations": r.iterations,
                })
            })
            .collect();
        let m = &self.machine;
        json!({
            "dims": {"T": self.dims.0, "dX": self.dims.1, "dU": self.dims.2},
            "samples": self.samples,
            "gmm_points": self.gmm_points.0,
            "gmm_dim": self.gmm_points.1,
            "clusters": self.clusters,
            "eta": self.eta, "kl": self.kl, "kl_target": self.kl_target,
            "threads": self.threads,
            "machine": {
                "cpu_model": m.cpu_model, "ghz": m.ghz, "isa": m.isa, "flop_per_cycle": m.flop_per_cycle,
                "peak_gflops": m.peak_gflops, "gemm_gflops": m.gemm_gflops,
            },
            "routines": routines,
        })
    }
}

impl fmt::Display for BenchReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.json {
            return write!(f, "{}", self.to_json());
        }
        let m = &self.machine;
        let (t, dx, du) = self.dims;
        writeln!(
            f,
            "gcl bench: T = {t}, dX = {dx}, dU = {du}; {} samples; GMM on {} points × {} dims, K = {}; {} thread",
            self.samples, self.gmm_points.0, self.gmm_points.1, self.clusters, self.threads
        )?;
        writeln!(
            f,
            "core: {} at {:.2} GHz, {} → peak {:.1} GFLOP/s ({} FLOP/cycle); GEMM 256³ reaches {:.1} GFLOP/s",
            m.cpu_model, m.ghz, m.isa, m.peak_gflops, m.flop_per_cycle, m.gemm_gflops
        )?;
        writeln!(f, "η search: η = {:.6e}, KL = {:.6} (target {:.3})", self.eta, self.kl, self.kl_target)?;
        writeln!(f)?;
        writeln!(f, "| routine | median ms | min ms | iterations | MFLOP | GFLOP/s | % of peak |")?;
        writeln!(f, "|---|---:|---:|---:|---:|---:|---:|")?;
        for r in &self.routines {
            let it = r.iterations.map(|i| i.to_string()).unwrap_or_default();
            writeln!(
                f,
                "| {} | {:.3} | {:.3} | {} | {:.2} | {:.2} | {:.1}% |",
                r.name,
                r.median_ms,
                r.min_ms,
                it,
                r.flop / 1e6,
                r.gflops,
                100.0 * r.gflops / m.peak_gflops
            )?;
        }
        writeln!(
            f,
            "\nMFLOP are those of the dense algorithm (GPS's NumPy code). The EM and the fit do fewer \
             (lifted E-step, pruned M-step, one prior evaluation for all steps), so their rates are \
             effective rates and may exceed the core's peak."
        )?;
        Ok(())
    }
}

/// The benchmark problem: everything the timed routines take as input.
struct Problem {
    dynamics: LinearGaussianDynamics,
    cost: TrajCost,
    prev: LinearGaussianPolicy,
    eta0: f64,
    step_mult: f64,
    traj_opt: TrajOptConfig,
    /// This iteration's samples (N × T).
    samples: SampleSet,
    /// The prior before this iteration: the buffered trajectories and their fitted GMM.
    prior: DynamicsPriorGmm,
    fit: DynamicsFitConfig,
}

const HORIZON: usize = 100;
const DX: usize = 26;
const DU: usize = 7;
const N_SAMPLES: usize = 5;
/// Batches of earlier samples in the prior's buffer (4 × 5 = the default 20 trajectories).
const PRIOR_BATCHES: usize = 4;

fn randn(rng: &mut ChaCha8Rng, r: usize, c: usize, s: f64) -> DMatrix<f64> {
    DMatrix::from_fn(r, c, |_, _| {
        let z: f64 = StandardNormal.sample(&mut *rng);
        s * z
    })
}

fn random_policy(rng: &mut ChaCha8Rng, scale: f64) -> Result<LinearGaussianPolicy> {
    let gain = (0..HORIZON).map(|_| randn(rng, DU, DX, scale)).collect();
    let bias = (0..HORIZON).map(|_| randn(rng, DU, 1, 0.3).column(0).into_owned()).collect();
    let covar = (0..HORIZON)
        .map(|_| {
            let m = randn(rng, DU, DU, 0.3);
            &m * m.transpose() + DMatrix::identity(DU, DU) * 0.2
        })
        .collect();
    LinearGaussianPolicy::new(gain, bias, covar)
}

/// A stable linear system `x' = A x + B u + c + N(0, W)` sampled under `policy`.
struct System {
    a: DMatrix<f64>,
    b: DMatrix<f64>,
    c: DVector<f64>,
    lw: DMatrix<f64>,
    x0: DVector<f64>,
}

impl System {
    fn simulate(&self, policy: &LinearGaussianPolicy, n: usize, rng: &mut ChaCha8Rng) -> Result<SampleSet> {
        let mut states = Vec::with_capacity(n * (HORIZON + 1) * DX);
        let mut actions = Vec::with_capacity(n * HORIZON * DU);
        for _ in 0..n {
            let mut x = &self.x0 + randn(rng, DX, 1, 0.3).column(0);
            for t in 0..HORIZON {
                let u = policy.gain(t) * &x + policy.bias(t) + policy.chol(t) * randn(rng, DU, 1, 1.0).column(0);
                states.extend(x.iter());
                actions.extend(u.iter());
                x = &self.a * &x + &self.b * &u + &self.c + &self.lw * randn(rng, DX, 1, 1.0).column(0);
            }
            states.extend(x.iter());
        }
        SampleSet::new(n, HORIZON, DX, DU, states, actions)
    }
}

fn generate(seed: u64) -> Result<Problem> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let a = DMatrix::identity(DX, DX) * 0.97 + randn(&mut rng, DX, DX, 0.05 / (DX as f64).sqrt());
    let b = randn(&mut rng, DX, DU, 0.3 / (DU as f64).sqrt());
    let c = randn(&mut rng, DX, 1, 0.05).column(0).into_owned();
    let sys =
        System { a, b, c, lw: DMatrix::identity(DX, DX) * 0.05, x0: randn(&mut rng, DX, 1, 1.0).column(0).into() };
    // Earlier iterations ran other controllers on the same system; their samples fill the buffer.
    let mut prior = DynamicsPriorGmm::new(DynamicsPriorGmmConfig::default());
    for _ in 0..PRIOR_BATCHES {
        let pol = random_policy(&mut rng, 0.1)?;
        prior.update(&sys.simulate(&pol, N_SAMPLES, &mut rng)?)?;
    }
    let prev = random_policy(&mut rng, 0.1)?;
    let samples = sys.simulate(&prev, N_SAMPLES, &mut rng)?;
    // The LQR runs on what this iteration's fit gives, as in GCL.
    let mut after = prior.clone();
    after.update(&samples)?;
    let fit = DynamicsFitConfig::default();
    let dynamics = fit_dynamics(&samples, Some(&after), &fit)?;
    let dz = DX + DU;
    let m = randn(&mut rng, dz, dz, 1.0);
    let cm = &m * m.transpose() / dz as f64 + DMatrix::identity(dz, dz) * 0.1;
    let cost = TrajCost {
        cc: vec![0.0; HORIZON],
        cv: (0..HORIZON).map(|_| randn(&mut rng, dz, 1, 1.0).column(0).into_owned()).collect(),
        cm: vec![cm; HORIZON],
    };
    Ok(Problem {
        dynamics,
        cost,
        prev,
        eta0: 1.0,
        step_mult: 1.0,
        traj_opt: TrajOptConfig::default(),
        samples,
        prior,
        fit,
    })
}

/// Median and minimum of `repeats` timed runs of `f` after one warm-up, in milliseconds.
fn time<F: FnMut()>(repeats: usize, mut f: F) -> (f64, f64) {
    f();
    let mut v: Vec<f64> = (0..repeats)
        .map(|_| {
            let t0 = Instant::now();
            f();
            t0.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    v.sort_by(f64::total_cmp);
    (v[v.len() / 2], v[0])
}

/// Dense FLOP counts (a multiply-add is 2) of the algorithms as GPS writes them; see
/// `docs/bench.md`. Small terms (vector updates, scalings) are included, loop overhead is not.
mod flops {
    pub(super) fn backward(t: usize, dx: usize, du: usize) -> f64 {
        let (t, x, u) = (t as f64, dx as f64, du as f64);
        let z = x + u;
        // −log p̂ quadratized (P̂K̂, K̂ᵀP̂K̂, P̂k̂, K̂ᵀP̂k̂), scaled and added to C.
        let prior = 2.0 * u * u * x + 2.0 * x * x * u + 2.0 * u * u + 2.0 * x * u + 4.0 * z * z;
        // Fᵀ V F, Fᵀ(v + V f).
        let value = 2.0 * x * x * z + 2.0 * z * z * x + 2.0 * x * x + 2.0 * x * z;
        // chol(Q_uu), Q_uu⁻¹ from the factor, chol(Σ), K and k by two triangular solves each.
        let solve = u * u * u / 3.0 + u * u * u + u * u * u / 3.0 + 2.0 * u * u * x + 2.0 * u * u;
        // V = Q_xx + Q_xu K, v = q_x + Q_xu k.
        let update = 2.0 * x * x * u + 2.0 * x * u;
        t * (prior + value + solve + update)
    }

    pub(super) fn forward(t: usize, dx: usize, du: usize) -> f64 {
        let (t, x, u) = (t as f64, dx as f64, du as f64);
        let z = x + u;
        t * (2.0 * u * x * x + 2.0 * u * u * x + 2.0 * u * x + 2.0 * x * z * z + 2.0 * x * x * z + 2.0 * x * z)
    }

    /// The expected log-ratio with both policies' `[dX+dU]²` quadratic forms (GPS
    /// `traj_distr_kl`): per policy KᵀPK, PK, Kᵀ P k, P from the factor; then μᵀ ΔM μ, ⟨Σ, ΔM⟩.
    pub(super) fn kl(t: usize, dx: usize, du: usize) -> f64 {
        let (t, x, u) = (t as f64, dx as f64, du as f64);
        let z = x + u;
        let per_policy = 2.0 * u * u * x + 2.0 * x * x * u + 2.0 * u * x + 2.0 * u * u + u * u * u;
        t * (2.0 * per_policy + 2.0 * z * z + 2.0 * z * z + 4.0 * z)
    }

    /// One E-step and M-step on N points, K clusters, D dims: whitening `N·D²` per cluster, the
    /// weighted scatter `N·D²`, the means `N·D`, a Cholesky and a triangular inverse `D³/3` each.
    pub(super) fn em_iteration(n: usize, d: usize, k: usize) -> f64 {
        let (n, d, k) = (n as f64, d as f64, k as f64);
        k * (2.0 * n * d * d + 2.0 * n * d * d + 2.0 * n * d + 2.0 * d * d * d / 3.0)
    }

    /// Per step: the prior's E-step on the N points (whitening `N·D²` per cluster), the mixture
    /// moments (`D²` per cluster), the scatter, the `(x, u)` Cholesky and the conditioning.
    pub(super) fn fit_dynamics(t: usize, n: usize, dx: usize, du: usize, k: usize) -> f64 {
        let (t, n, x, u, k) = (t as f64, n as f64, dx as f64, du as f64, k as f64);
        let d = 2.0 * x + u;
        let xu = x + u;
        let prior = k * (2.0 * n * d * d + 2.0 * d * d);
        let fit = 2.0 * n * d * d + xu * xu * xu / 3.0 + 2.0 * xu * xu * x + 2.0 * x * xu * x;
        t * (prior + fit)
    }
}

fn machine(gemm_gflops: f64) -> MachineInfo {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |name: &str| {
        info.lines()
            .find(|l| l.split(':').next().is_some_and(|k| k.trim() == name))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_string())
    };
    let cpu_model = field("model name").unwrap_or_else(|| "unknown".into());
    let ghz = field("cpu MHz").and_then(|v| v.parse::<f64>().ok()).map(|m| m / 1e3).unwrap_or(f64::NAN);
    let flags: Vec<String> = field("flags").unwrap_or_default().split_whitespace().map(String::from).collect();
    let has = |f: &str| flags.iter().any(|g| g == f);
    let (isa, lanes) = if has("avx512f") && has("fma") {
        ("avx512f+fma", 8.0)
    } else if has("avx2") && has("fma") {
        ("avx2+fma", 4.0)
    } else {
        ("sse2", 2.0)
    };
    // Two FMA ports, each `lanes` f64 wide, two FLOP per FMA; without FMA, one add and one mul.
    let flop_per_cycle = 2.0 * lanes * 2.0;
    MachineInfo { cpu_model, ghz, isa: isa.into(), flop_per_cycle, peak_gflops: ghz * flop_per_cycle, gemm_gflops }
}

fn gemm_rate() -> f64 {
    let n = 256;
    let a = DMatrix::from_fn(n, n, |i, j| ((i * n + j) as f64 * 0.001).sin());
    let b = a.transpose();
    let mut c = DMatrix::zeros(n, n);
    let (med, _) = time(10, || mm(fm_mut(&mut c), false, 1.0, fm(&a), fm(&b)));
    black_box(&c);
    2.0 * (n * n * n) as f64 / (med * 1e-3) / 1e9
}

/// Runs the benchmark.
pub fn run(opts: &BenchOptions) -> Result<BenchReport> {
    if opts.repeats == 0 || opts.em_iterations == 0 {
        return Err(Error::InvalidArgument(format!(
            "bench needs repeats ≥ 1 and em_iterations ≥ 1, got {} and {}",
            opts.repeats, opts.em_iterations
        )));
    }
    let p = match &opts.inputs {
        Some(dir) => read_problem(dir)?,
        None => generate(opts.seed)?,
    };
    let (horizon, dx, du) = (p.prev.horizon(), p.prev.dx(), p.prev.du());
    let reps = opts.repeats;
    let mut routines = Vec::new();
    let mut push = |name: &str, what: &str, (median_ms, min_ms): (f64, f64), reps, flop: f64, it: Option<usize>| {
        routines.push(RoutineTiming {
            name: name.into(),
            what: what.into(),
            median_ms,
            min_ms,
            repeats: reps,
            flop,
            gflops: flop / (median_ms * 1e-3) / 1e9,
            iterations: it,
        })
    };

    // The η search first: the single passes are timed at the η it lands on.
    let mut solver = TrajOptLqr::new(p.traj_opt, horizon, dx, du);
    let res = solver.update(&p.prev, &p.dynamics, &p.cost, p.eta0, p.step_mult)?;
    let c = p.traj_opt;
    let mut ws = LqrWorkspace::new(horizon, dx, du);
    let mut pol = LinearGaussianPolicy::zeroed(horizon, dx, du);
    let mut marg = Marginals::zeros(horizon, dx, du);
    let t_back = time(reps, || {
        ws.set_prior(&p.prev);
        let e = backward_into(&p.dynamics, &p.cost, res.eta, c.into(), &mut ws, &mut pol);
        black_box(e.ok());
    });
    push(
        "backward",
        "one backward pass at the final η (incl. the −log p̂ quadratization)",
        t_back,
        reps,
        flops::backward(horizon, dx, du),
        None,
    );
    let t_fwd = time(reps, || forward_into(&pol, &p.dynamics, &mut ws, &mut marg, Blocks::Joint));
    push("forward", "one forward pass (state-action marginals)", t_fwd, reps, flops::forward(horizon, dx, du), None);
    let mut kl_val = 0.0;
    let t_kl = time(reps, || kl_val = kl::kl_unchecked(&marg, &pol, &p.prev).iter().sum());
    push("kl", "KL(p ‖ p̂) of one policy", t_kl, reps, flops::kl(horizon, dx, du), None);
    let t_upd = time(reps, || {
        black_box(solver.update(&p.prev, &p.dynamics, &p.cost, p.eta0, p.step_mult).ok());
    });
    let per_itr = flops::backward(horizon, dx, du) + flops::forward(horizon, dx, du) + flops::kl(horizon, dx, du);
    push(
        "update",
        "TrajOptLqr::update: the full η search from η0",
        t_upd,
        reps,
        res.iterations as f64 * per_itr,
        Some(res.iterations),
    );

    // The prior update: this iteration's samples enter the buffer and the GMM is refitted,
    // warm-started from the previous fit.
    let slow_reps = reps.div_ceil(4).max(3);
    let mut after = p.prior.clone();
    after.update(&p.samples)?;
    let k = after.gmm().num_clusters();
    let data = after.data();
    let (npts, d) = data.shape();
    let prior_iters = after.gmm().log_likelihoods().len();
    let t_prior = time(slow_reps, || {
        let mut q = p.prior.clone();
        black_box(q.update(&p.samples).ok());
    });
    push(
        "prior_update",
        "DynamicsPriorGmm::update: buffer the samples, EM warm-started until converged",
        t_prior,
        slow_reps,
        prior_iters as f64 * flops::em_iteration(npts, d, k),
        Some(prior_iters),
    );
    // EM for a fixed number of iterations from the previous fit: the per-iteration cost.
    let em_cfg = GmmConfig { max_iterations: opts.em_iterations, rel_tol: f64::NEG_INFINITY, ..p.prior.config().gmm };
    let mut em = p.prior.gmm().clone();
    let t_em = time(slow_reps, || {
        em = p.prior.gmm().clone();
        black_box(em.update(&data, k, &em_cfg).ok());
    });
    let per = |(a, b): (f64, f64)| (a / opts.em_iterations as f64, b / opts.em_iterations as f64);
    push(
        "em_iteration",
        "one EM iteration (E-step + M-step), from a fixed-length warm-started run",
        per(t_em),
        slow_reps,
        flops::em_iteration(npts, d, k),
        Some(opts.em_iterations),
    );
    let mut fitted = None;
    let t_fit = time(reps, || fitted = fit_dynamics(&p.samples, Some(&after), &p.fit).ok());
    let fitted = fitted.ok_or_else(|| Error::InvalidArgument("the benchmark's dynamics fit failed".into()))?;
    push(
        "fit_dynamics",
        "fit_dynamics with the GMM prior (N samples × T steps)",
        t_fit,
        reps,
        flops::fit_dynamics(horizon, p.samples.len(), dx, du, k),
        None,
    );

    let report = BenchReport {
        dims: (horizon, dx, du),
        samples: p.samples.len(),
        gmm_points: (npts, d),
        clusters: k,
        eta: res.eta,
        kl: res.kl,
        kl_target: res.kl_target,
        routines,
        machine: machine(gemm_rate()),
        threads: 1,
        json: opts.json,
    };
    if let Some(dir) = &opts.write_inputs {
        let mut w = Writer::new(dir)?;
        write_problem(&mut w, &p)?;
        // Results for the other side's check.
        w.policy("out_backward", &pol);
        w.policy("out_update", &res.policy);
        w.stack("out_forward_sigma", &marg.sigma);
        w.vecs("out_forward_mu", &marg.mu);
        w.stack("out_fit_fm", &fitted.fm);
        w.vecs("out_fit_fv", &fitted.fv);
        w.stack("out_fit_dyn_covar", &fitted.dyn_covar);
        w.array("out_fit_x0mu", vec![dx], fitted.x0mu.as_slice().to_vec());
        w.matrix("out_fit_x0sigma", &fitted.x0sigma);
        w.gmm("out_em", &em);
        w.gmm("prior_after", after.gmm());
        let em_ll = em.log_likelihoods().to_vec();
        let prior_ll = after.gmm().log_likelihoods().to_vec();
        w.results = json!({
            "eta": res.eta, "kl": res.kl, "kl_target": res.kl_target, "iterations": res.iterations,
            "converged": res.converged, "backward_kl": kl_val,
            "em_iterations": opts.em_iterations, "em_ll": em_ll,
            "prior_iterations": prior_iters, "prior_ll": prior_ll, "clusters": k,
            "report": report.to_value(),
        });
        w.finish()?;
    }
    Ok(report)
}

fn io_err(path: &Path, e: impl fmt::Display) -> Error {
    Error::InvalidArgument(format!("bench inputs {}: {e}", path.display()))
}

/// Collects arrays into a directory: raw little-endian f64, row-major, described in header.json.
struct Writer {
    dir: PathBuf,
    arrays: Map<String, Value>,
    data: Vec<(String, Vec<f64>)>,
    scalars: Value,
    results: Value,
}

impl Writer {
    fn new(dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
        Ok(Writer {
            dir: dir.to_path_buf(),
            arrays: Map::new(),
            data: Vec::new(),
            scalars: json!({}),
            results: json!({}),
        })
    }

    fn array(&mut self, name: &str, shape: Vec<usize>, v: Vec<f64>) {
        debug_assert_eq!(shape.iter().product::<usize>(), v.len());
        let file = format!("{name}.f64");
        self.arrays.insert(name.into(), json!({"shape": shape, "file": file}));
        self.data.push((file, v));
    }

    fn matrix(&mut self, name: &str, m: &DMatrix<f64>) {
        self.array(name, vec![m.nrows(), m.ncols()], m.transpose().as_slice().to_vec());
    }

    fn stack(&mut self, name: &str, ms: &[DMatrix<f64>]) {
        let (r, c) = ms.first().map(|m| m.shape()).unwrap_or((0, 0));
        let v = ms.iter().flat_map(|m| m.transpose().as_slice().to_vec()).collect();
        self.array(name, vec![ms.len(), r, c], v);
    }

    fn vecs(&mut self, name: &str, vs: &[DVector<f64>]) {
        let n = vs.first().map(|v| v.len()).unwrap_or(0);
        self.array(name, vec![vs.len(), n], vs.iter().flat_map(|v| v.iter().copied()).collect());
    }

    fn policy(&mut self, name: &str, p: &LinearGaussianPolicy) {
        self.stack(&format!("{name}_gain"), &p.gain);
        self.vecs(&format!("{name}_bias"), &p.bias);
        self.stack(&format!("{name}_covar"), &p.covar);
    }

    fn gmm(&mut self, name: &str, g: &Gmm) {
        self.vecs(&format!("{name}_mu"), g.means());
        self.stack(&format!("{name}_sigma"), g.covariances());
        let lw = g.log_weights().to_vec();
        self.array(&format!("{name}_logmass"), vec![lw.len()], lw);
    }

    fn samples(&mut self, name: &str, s: &SampleSet) {
        let (n, t, dx, du) = (s.len(), s.horizon(), s.dx(), s.du());
        self.array(&format!("{name}_states"), vec![n, t + 1, dx], (0..n).flat_map(|i| s.states(i).to_vec()).collect());
        self.array(&format!("{name}_actions"), vec![n, t, du], (0..n).flat_map(|i| s.actions(i).to_vec()).collect());
    }

    fn finish(self) -> Result<()> {
        for (file, v) in &self.data {
            let path = self.dir.join(file);
            let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
            std::fs::write(&path, bytes).map_err(|e| io_err(&path, e))?;
        }
        let header = json!({
            "format": "gcl-bench-v1: raw little-endian f64, row-major",
            "arrays": Value::Object(self.arrays),
            "scalars": self.scalars,
            "results": self.results,
        });
        let path = self.dir.join("header.json");
        let text = serde_json::to_string_pretty(&header).map_err(|e| io_err(&path, e))?;
        std::fs::write(&path, text).map_err(|e| io_err(&path, e))
    }
}

fn write_problem(w: &mut Writer, p: &Problem) -> Result<()> {
    let d = &p.dynamics;
    let (horizon, dx, du) = (d.horizon(), d.dx(), d.du());
    w.stack("fm", &d.fm);
    w.vecs("fv", &d.fv);
    w.stack("dyn_covar", &d.dyn_covar);
    w.array("x0mu", vec![dx], d.x0mu.as_slice().to_vec());
    w.matrix("x0sigma", &d.x0sigma);
    w.array("cc", vec![horizon], p.cost.cc.clone());
    w.vecs("cv", &p.cost.cv);
    w.stack("cm", &p.cost.cm);
    w.policy("prev", &p.prev);
    w.samples("samples", &p.samples);
    w.samples("buffer", &p.prior.buffer()?);
    w.gmm("prior_before", p.prior.gmm());
    let c = p.traj_opt;
    let pc = p.prior.config();
    w.scalars = json!({
        "T": horizon, "dX": dx, "dU": du, "N": p.samples.len(),
        "eta0": p.eta0, "step_mult": p.step_mult,
        "nu": c.nu, "kl_step": c.kl_step, "min_eta": c.min_eta, "max_eta": c.max_eta, "del0": c.del0,
        "max_iterations": c.max_iterations,
        "regularization": p.fit.regularization, "initial_state_var": p.fit.initial_state_var,
        "prior_min_samples_per_cluster": pc.min_samples_per_cluster, "prior_max_clusters": pc.max_clusters,
        "prior_max_samples": pc.max_samples, "prior_strength": pc.strength,
        "gmm_max_iterations": pc.gmm.max_iterations, "gmm_rel_tol": pc.gmm.rel_tol, "gmm_reg": pc.gmm.reg,
        "prior_n_fit": p.prior.gmm().num_points(),
    });
    Ok(())
}

/// Reads a directory written with `write_inputs` back into a [`Problem`].
fn read_problem(dir: &Path) -> Result<Problem> {
    let hpath = dir.join("header.json");
    let text = std::fs::read_to_string(&hpath).map_err(|e| io_err(&hpath, e))?;
    let h: Value = serde_json::from_str(&text).map_err(|e| io_err(&hpath, e))?;
    let sc = |k: &str| h["scalars"][k].as_f64().ok_or_else(|| io_err(&hpath, format!("scalar {k} missing")));
    let sz = |k: &str| sc(k).map(|v| v as usize);
    let arr = |name: &str| -> Result<(Vec<usize>, Vec<f64>)> {
        let a = &h["arrays"][name];
        let shape: Vec<usize> = a["shape"]
            .as_array()
            .ok_or_else(|| io_err(&hpath, format!("array {name} missing")))?
            .iter()
            .map(|v| v.as_u64().unwrap_or(0) as usize)
            .collect();
        let file = a["file"].as_str().ok_or_else(|| io_err(&hpath, format!("array {name} has no file")))?;
        let path = dir.join(file);
        let bytes = std::fs::read(&path).map_err(|e| io_err(&path, e))?;
        let want = shape.iter().product::<usize>();
        if bytes.len() != 8 * want {
            return Err(io_err(&path, format!("{} bytes, expected {} for shape {shape:?}", bytes.len(), 8 * want)));
        }
        let v = bytes.chunks_exact(8).map(|b| f64::from_le_bytes(b.try_into().unwrap_or([0; 8]))).collect();
        Ok((shape, v))
    };
    let stack = |name: &str| -> Result<Vec<DMatrix<f64>>> {
        let (s, v) = arr(name)?;
        if s.len() != 3 {
            return Err(io_err(&hpath, format!("array {name} has shape {s:?}, expected 3 dims")));
        }
        Ok(v.chunks_exact((s[1] * s[2]).max(1)).map(|c| DMatrix::from_row_slice(s[1], s[2], c)).collect())
    };
    let vecs = |name: &str| -> Result<Vec<DVector<f64>>> {
        let (s, v) = arr(name)?;
        if s.len() != 2 {
            return Err(io_err(&hpath, format!("array {name} has shape {s:?}, expected 2 dims")));
        }
        Ok(v.chunks_exact(s[1].max(1)).map(DVector::from_column_slice).collect())
    };
    let matrix = |name: &str| -> Result<DMatrix<f64>> {
        let (s, v) = arr(name)?;
        if s.len() != 2 {
            return Err(io_err(&hpath, format!("array {name} has shape {s:?}, expected 2 dims")));
        }
        Ok(DMatrix::from_row_slice(s[0], s[1], &v))
    };
    let samples = |name: &str| -> Result<SampleSet> {
        let (s, x) = arr(&format!("{name}_states"))?;
        let (_, u) = arr(&format!("{name}_actions"))?;
        if s.len() != 3 || s[1] == 0 {
            return Err(io_err(&hpath, format!("{name}_states has shape {s:?}, expected [N, T+1, dX]")));
        }
        SampleSet::new(s[0], s[1] - 1, s[2], sz("dU")?, x, u)
    };
    let dynamics = LinearGaussianDynamics::new(
        stack("fm")?,
        vecs("fv")?,
        stack("dyn_covar")?,
        arr("x0mu")?.1.into(),
        matrix("x0sigma")?,
    )?;
    let cost = TrajCost { cc: arr("cc")?.1, cv: vecs("cv")?, cm: stack("cm")? };
    let prev = LinearGaussianPolicy::new(stack("prev_gain")?, vecs("prev_bias")?, stack("prev_covar")?)?;
    let traj_opt = TrajOptConfig {
        nu: sc("nu")?,
        kl_step: sc("kl_step")?,
        min_eta: sc("min_eta")?,
        max_eta: sc("max_eta")?,
        del0: sc("del0")?,
        max_iterations: sz("max_iterations")?,
    };
    let gmm_cfg = GmmConfig {
        max_iterations: sz("gmm_max_iterations")?,
        rel_tol: sc("gmm_rel_tol")?,
        reg: sc("gmm_reg")?,
        ..Default::default()
    };
    let pc = DynamicsPriorGmmConfig {
        min_samples_per_cluster: sz("prior_min_samples_per_cluster")?,
        max_clusters: sz("prior_max_clusters")?,
        max_samples: sz("prior_max_samples")?,
        strength: sc("prior_strength")?,
        gmm: gmm_cfg,
    };
    let logmass = arr("prior_before_logmass")?.1;
    let gmm = Gmm::from_parts(vecs("prior_before_mu")?, stack("prior_before_sigma")?, logmass, sz("prior_n_fit")?)?;
    let prior = DynamicsPriorGmm::from_parts(pc, &samples("buffer")?, gmm)?;
    Ok(Problem {
        dynamics,
        cost,
        prev,
        eta0: sc("eta0")?,
        step_mult: sc("step_mult")?,
        traj_opt,
        samples: samples("samples")?,
        prior,
        fit: DynamicsFitConfig { regularization: sc("regularization")?, initial_state_var: sc("initial_state_var")? },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inputs_round_trip_through_a_directory() {
        let dir = std::env::temp_dir().join(format!("gcl-bench-test-{}", std::process::id()));
        let opts = BenchOptions { write_inputs: Some(dir.clone()), repeats: 1, em_iterations: 1, ..Default::default() };
        let a = run(&opts).unwrap();
        let b = run(&BenchOptions { inputs: Some(dir.clone()), repeats: 1, em_iterations: 1, ..Default::default() })
            .unwrap();
        std::fs::remove_dir_all(&dir).ok();
        assert_eq!((a.eta, a.kl), (b.eta, b.kl));
        assert!(a.routines.iter().all(|r| r.median_ms > 0.0 && r.flop > 0.0));
        assert!(a.to_json().starts_with('{') && !a.to_json().contains('\n'));
        assert!(a.to_string().contains("| backward |"));
        assert!(run(&BenchOptions { repeats: 0, ..Default::default() }).is_err());
    }
}
