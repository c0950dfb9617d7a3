//! A Gaussian mixture fitted by EM (GPS's `utility/gmm.py`), used as the dynamics prior.
//!
//! Points are the rows of an `[N, D]` matrix. The work of an EM iteration is two kinds of product:
//!
//! - **E-step as one GEMM.** `(x − μ)ᵀ P (x − μ)` (P = Σ⁻¹) is linear in the lifted features
//!   `φ(x̃) = [x̃_j x̃_l (j ≤ l), x̃, 1]` of the centred point `x̃ = x − c`, so all N × K
//!   Mahalanobis terms are `Φ [N, F] × C [F, K]` with `F = D(D+1)/2 + D + 1`: half the FLOPs of
//!   K whitenings `(X − 1μᵀ) L⁻ᵀ` (the symmetric half of P only) and one well-shaped product
//!   instead of K thin ones. Φ is built block by block of rows, each block while it is in cache
//!   (`LIFT_BUDGET`); C from the factors after each M-step. Centring at the data mean keeps the
//!   cancellation between the three terms small.
//! - **A sparse posterior.** Responsibilities in D ≈ 60 are sharply peaked: a point is within
//!   e⁻⁶⁴ of its best cluster for one or two clusters only. Posterior entries below that
//!   (`R_SKIP`) are dropped before any `exp` (the posterior is kept as per-cluster lists of
//!   points), and normalized weights below `W_SKIP` are skipped in the means and scatters; the
//!   mass either leaves out is below 1e-19 of any cluster that keeps its mass, under f64
//!   rounding. A test checks the whole EM against the dense formulas to 1e-9.
//! - **Rebooted clusters shared.** GPS refits a cluster whose mass falls below 1e-4/K to all points
//!   with equal weights; every such cluster gets that same fit, computed once per update, and
//!   shares its factors and its E-step column (`same_as`).
//!
//! The NumPy implementation in `scripts/bench_gcl_numpy.py` (per-cluster whitening, no skipping)
//! agrees with this one to 4e-11 in the log-likelihood on the benchmark problem.

use faer::MatRef;
use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::NiwPrior;
use crate::error::{Error, Result, check_finite};
use crate::linalg::{
    add_scaled, cholesky_partial_strided, fm, fm_mut, logsumexp, mm, solve_right_lower_in_place, symmetrize,
};

/// Normalized responsibilities at or below this are left out of the M-step (see the module doc:
/// a cluster that keeps its mass has ≥ 1e-4/K of it, so the left-out part is < N·1e-25/(1e-4/K)
/// relative, far below rounding).
const W_SKIP: f64 = 1e-25;

/// Terms more than this below the largest of a log-sum-exp are left out: each is < e⁻⁵⁰ ≈ 2e-22
/// of the sum, so even 2000 of them change it by less than 1e-18 (under f64 rounding), and the
/// `exp` of the many negligible entries of a peaked posterior is never computed.
const LSE_SKIP: f64 = -50.0;

/// `exp(v)` for `v > LSE_SKIP`, else 0; `exp` only sees arguments ≥ `LSE_SKIP`: LLVM evaluates
/// `exp` on both sides of the branch, and results in the subnormal range are ≈ 50× slower.
fn exp_or_zero(v: f64) -> f64 {
    let e = v.max(LSE_SKIP).exp();
    if v > LSE_SKIP { e } else { 0.0 }
}

/// Number of lifted features for dimension d: the pairs j ≤ l, the linear terms and the constant.
fn lifted_width(d: usize) -> usize {
    d * (d + 1) / 2 + d + 1
}

/// `xt ← pts − 1cᵀ` (both `[n, D]`, column-major).
fn center_into(pts: &DMatrix<f64>, c: &DVector<f64>, xt: &mut DMatrix<f64>) {
    let n = pts.nrows();
    for j in 0..pts.ncols() {
        let (src, dst) = (&pts.as_slice()[j * n..(j + 1) * n], &mut xt.as_mut_slice()[j * n..(j + 1) * n]);
        for (o, v) in dst.iter_mut().zip(src) {
            *o = v - c[j];
        }
    }
}

/// Lifted entries per block of the E-step (690 KiB): a block's features and the coefficients
/// (470 KiB at D = 59 and 33 distinct clusters) stay in a core's 2 MiB L2, so the product runs
/// at compute speed instead of streaming all of Φ (29 MB at 2,000 × 59) from memory each
/// iteration; at small D a block holds all the rows (one product, no per-call overhead).
const LIFT_BUDGET: usize = 48 * 1830;

/// Rows per lifted block in `R^d`: 48 at D = 59.
fn lift_rows(d: usize) -> usize {
    (LIFT_BUDGET / lifted_width(d)).max(8)
}

/// Length of the lifted-block scratch [`Gmm::estep_lifted`] needs for `n` points in `R^d`.
fn lift_scratch(n: usize, d: usize) -> usize {
    n.min(lift_rows(d)) * lifted_width(d)
}

/// `out ← φ(x̃)` for rows `r0..r0 + b` of the centred points `xt` (`[n, D]`, column-major), as a
/// column-major `[b, lifted_width(D)]` slice: first the products `x̃_j x̃_l` for `l ≤ j` (l outer),
/// then `x̃`, then 1.
fn lift_block(xt: &DMatrix<f64>, r0: usize, b: usize, out: &mut [f64]) {
    let (n, d) = xt.shape();
    let x = xt.as_slice();
    let col = |j: usize| &x[j * n + r0..j * n + r0 + b];
    let mut f = 0;
    for l in 0..d {
        let xl = col(l);
        for j in l..d {
            for ((v, a), c) in out[f * b..(f + 1) * b].iter_mut().zip(xl).zip(col(j)) {
                *v = a * c;
            }
            f += 1;
        }
    }
    for j in 0..d {
        out[(f + j) * b..(f + j + 1) * b].copy_from_slice(col(j));
    }
    out[(f + d) * b..(f + d + 1) * b].fill(1.0);
}

/// Row-wise log-sum-exp of the column-major `[n, k]` slice `v`, into `out` (`[n]`).
fn row_logsumexp(v: &[f64], n: usize, k: usize, max: &mut [f64], out: &mut [f64]) {
    max.fill(f64::NEG_INFINITY);
    for c in 0..k {
        for (m, x) in max.iter_mut().zip(&v[c * n..(c + 1) * n]) {
            *m = m.max(*x);
        }
    }
    out.fill(0.0);
    for c in 0..k {
        for ((s, m), x) in out.iter_mut().zip(max.iter()).zip(&v[c * n..(c + 1) * n]) {
            *s += exp_or_zero(x - m);
        }
    }
    for (s, m) in out.iter_mut().zip(max.iter()) {
        *s = if *m == f64::NEG_INFINITY { *m } else { m + s.ln() };
    }
}

/// Entries more than this below their row's largest are dropped from the EM posterior: each is
/// < e⁻⁶⁴ of that row's mass, so a cluster's mass loses < N·e⁻⁶⁴ ≈ 3e-25, under 2e-19 of any
/// cluster that keeps its mass (≥ 1e-4/K), i.e. below f64 rounding.
const R_SKIP: f64 = -64.0;

/// The EM posterior, sparse (see the module doc), normalized per cluster after the E-step.
struct Posterior {
    /// Per cluster, the points within [`R_SKIP`] of their row's best cluster, in point order.
    active: Vec<Vec<usize>>,
    /// Their weights, aligned with `active`: `exp(logobs − row max)`, then the responsibility,
    /// then the responsibility over the cluster's mass.
    weight: Vec<Vec<f64>>,
    /// Clusters that lost their mass and are refitted to all points with equal weights (GPS).
    reboot: Vec<bool>,
}

/// The log mass of a cluster that lost all of it (ln of the smallest normal f64).
const LOG_MASS_FLOOR: f64 = -708.0;

/// `max[i] = max_k v_ik` for the column-major `[n, k]` slice `v`.
fn row_max_into(v: &[f64], n: usize, k: usize, max: &mut [f64]) {
    max.fill(f64::NEG_INFINITY);
    for c in 0..k {
        for (m, x) in max.iter_mut().zip(&v[c * n..(c + 1) * n]) {
            *m = m.max(*x);
        }
    }
}

/// `ln Σ exp(v)` skipping the `exp` of entries more than `−LSE_SKIP` below the maximum.
fn logsumexp_sparse(v: &[f64]) -> f64 {
    let m = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if m == f64::NEG_INFINITY {
        return m;
    }
    m + v.iter().map(|x| exp_or_zero(x - m)).sum::<f64>().ln()
}

/// EM settings. Defaults are GPS's where GPS has one.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GmmConfig {
    /// Most EM iterations (GPS `max_iterations`, 100).
    pub max_iterations: usize,
    /// Stop when the log-likelihood changes by less than this fraction of its previous value's
    /// magnitude (1e-5). This is GPS's rule (`|ll − prevll| < 1e-5·prevll`) with the sign made
    /// safe: GPS's never fires for a negative log-likelihood. On the benchmark's prior update
    /// (2,000 points, D = 59, K = 50) both stop after 20 E-steps. GPS also stops on any decrease;
    /// EM cannot decrease the likelihood beyond rounding and the covariance regularization, so
    /// a decrease is treated as a small change and ends the fit here too.
    pub rel_tol: f64,
    /// Added to every covariance's diagonal after each M-step (GPS: 1e-6).
    pub reg: f64,
    /// Seed of the k-means++ initialization.
    pub seed: u64,
    /// Start from the previous fit when K and D are unchanged (GPS `warmstart`, true).
    pub warmstart: bool,
}

impl Default for GmmConfig {
    fn default() -> Self {
        GmmConfig { max_iterations: 100, rel_tol: 1e-5, reg: 1e-6, seed: 0, warmstart: true }
    }
}

/// A K-component Gaussian mixture over `R^D`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Gmm {
    mu: Vec<DVector<f64>>,
    sigma: Vec<DMatrix<f64>>,
    logmass: Vec<f64>,
    /// L_k⁻¹ for Σ_k = L_k L_kᵀ, cached for the E-step.
    chol_inv: Vec<DMatrix<f64>>,
    /// Σ_i log (L_k)_ii = ½ log det Σ_k.
    half_logdet: Vec<f64>,
    /// The centre c of the lifted E-step (the mean of the last fit's data), `[D]`.
    center: DVector<f64>,
    /// Column k: `[P_jl (j ≥ l, off-diagonal doubled); −2 P μ̃; μ̃ᵀ P μ̃]` with P = Σ_k⁻¹ and
    /// μ̃ = μ_k − c, so that `φ(x̃)·coef_k = (x − μ_k)ᵀ P (x − μ_k)`. `[lifted_width(D), K]`.
    coef: DMatrix<f64>,
    /// `same_as[k] = j ≤ k`: cluster k has exactly the parameters of cluster j (rebooted
    /// clusters all hold the equal-weight fit), so its factors and E-step column are j's.
    same_as: Vec<usize>,
    /// Column of `coef` holding each cluster's distances (distinct parameter sets only).
    coef_col: Vec<usize>,
    n_fit: usize,
    log_likelihoods: Vec<f64>,
}

impl Gmm {
    /// An empty mixture; [`update`](Self::update) fits it.
    pub fn new() -> Self {
        Self::default()
    }

    /// K
    pub fn num_clusters(&self) -> usize {
        self.mu.len()
    }
    /// Component means μ_k, `[D]` each.
    pub fn means(&self) -> &[DVector<f64>] {
        &self.mu
    }
    /// Component covariances Σ_k, `[D, D]` each.
    pub fn covariances(&self) -> &[DMatrix<f64>] {
        &self.sigma
    }
    /// Mixing weights π_k.
    pub fn weights(&self) -> Vec<f64> {
        self.logmass.iter().map(|l| l.exp()).collect()
    }
    /// Log mixing weights log π_k.
    pub fn log_weights(&self) -> &[f64] {
        &self.logmass
    }

    /// A fitted mixture from its parameters: means `[D]`, covariances `[D, D]` (symmetric
    /// positive definite) and log weights, one per cluster, as if fitted to `n_fit` points (the
    /// N of [`inference`](Self::inference)). A later [`update`](Self::update) warm-starts from it.
    pub fn from_parts(
        mu: Vec<DVector<f64>>,
        sigma: Vec<DMatrix<f64>>,
        log_weights: Vec<f64>,
        n_fit: usize,
    ) -> Result<Self> {
        let k = mu.len();
        if k == 0 {
            return Err(Error::InvalidArgument("a GMM needs K ≥ 1 clusters, got 0".into()));
        }
        let d = mu[0].len();
        if sigma.len() != k || log_weights.len() != k {
            return Err(Error::InvalidArgument(format!(
                "GMM parts: {k} means, {} covariances and {} weights; expected the same number",
                sigma.len(),
                log_weights.len()
            )));
        }
        for c in 0..k {
            if mu[c].len() != d || sigma[c].shape() != (d, d) {
                return Err(Error::dim(format!("GMM cluster {c} dimension"), mu[c].len(), d));
            }
            check_finite(&format!("GMM cluster {c} mean"), mu[c].as_slice())?;
            check_finite(&format!("GMM cluster {c} covariance"), sigma[c].as_slice())?;
        }
        check_finite("GMM log weights", &log_weights)?;
        let mut g = Gmm {
            mu,
            sigma,
            logmass: log_weights,
            chol_inv: vec![DMatrix::zeros(d, d); k],
            half_logdet: vec![0.0; k],
            center: DVector::zeros(d),
            coef: DMatrix::zeros(0, 0),
            same_as: (0..k).collect(),
            coef_col: Vec::new(),
            n_fit,
            log_likelihoods: Vec::new(),
        };
        // Centre at the mixture mean: the fit's data mean, up to the last M-step.
        let total: f64 = g.logmass.iter().map(|l| l.exp()).sum();
        for c in 0..k {
            g.center.axpy(g.logmass[c].exp() / total, &g.mu[c], 1.0);
        }
        g.refresh_factors()?;
        Ok(g)
    }
    /// Number of points of the last fit.
    pub fn num_points(&self) -> usize {
        self.n_fit
    }
    /// Total log-likelihood of the data at each EM iteration of the last fit, before that
    /// iteration's M-step (so entry i is the likelihood of the parameters after i M-steps).
    pub fn log_likelihoods(&self) -> &[f64] {
        &self.log_likelihoods
    }

    /// Runs EM on the rows of `data` with `k` clusters, warm-started from the current fit when
    /// allowed and compatible, else initialized by k-means++ and a few Lloyd steps.
    pub fn update(&mut self, data: &DMatrix<f64>, k: usize, config: &GmmConfig) -> Result<()> {
        let (n, d) = data.shape();
        if k == 0 {
            return Err(Error::InvalidArgument("a GMM needs K ≥ 1 clusters, got 0".into()));
        }
        if n < k {
            return Err(Error::TooFewSamples { what: format!("a {k}-cluster GMM"), got: n, need: k });
        }
        check_finite("GMM data", data.as_slice())?;
        let warm = config.warmstart && self.mu.len() == k && self.mu.first().is_some_and(|m| m.len() == d);
        if !warm {
            self.init_kmeans(data, k, config)?;
        }
        self.n_fit = n;
        self.log_likelihoods.clear();
        // Centre the lifted E-step at the data mean (the factors stay; only the coefficients move).
        self.center = data.row_sum().transpose() / n as f64;
        self.refresh_coefs();

        let mut xt = DMatrix::zeros(n, d);
        center_into(data, &self.center, &mut xt);
        let mut lifted = vec![0.0; lift_scratch(n, d)];
        let mut logobs = DMatrix::zeros(n, k);
        let mut dist = DMatrix::zeros(0, 0);
        // The posterior kept sparse: per cluster, the points within R_SKIP of their row's best
        // cluster (in point order) and their weights; the rest are below e⁻⁶⁴ of the row (see
        // R_SKIP) and are neither exponentiated nor visited again. Peaked posteriors keep a few
        // percent of the N × K entries.
        let mut post = Posterior { active: vec![Vec::new(); k], weight: vec![Vec::new(); k], reboot: vec![false; k] };
        let mut buf = vec![0.0; n * d];
        // The fit to all points with equal weights, which every rebooted cluster gets.
        let mut uniform = None;
        let mut row_max = vec![0.0; n];
        let mut row_sum = vec![0.0; n];
        let mut prevll = f64::NEG_INFINITY;
        for _ in 0..config.max_iterations {
            self.estep_lifted(&xt, &mut lifted, &mut dist, &mut logobs);
            // e_ik = exp(logobs_ik − max_i) for the kept entries, Σ_k e_ik per row; the posterior
            // is e_ik / Σ_k e_ik and ln p(x_i) = max_i + ln Σ_k e_ik.
            row_max_into(logobs.as_slice(), n, k, &mut row_max);
            row_sum.fill(0.0);
            for c in 0..k {
                let (a, e) = (&mut post.active[c], &mut post.weight[c]);
                a.clear();
                e.clear();
                for (i, (x, m)) in logobs.as_slice()[c * n..(c + 1) * n].iter().zip(&row_max).enumerate() {
                    let v = x - m;
                    if v > R_SKIP {
                        a.push(i);
                        e.push(v);
                    }
                }
                for (v, &i) in e.iter_mut().zip(a.iter()) {
                    *v = v.exp();
                    row_sum[i] += *v;
                }
            }
            let ll: f64 = row_max.iter().zip(&row_sum).map(|(m, s)| m + s.ln()).sum();
            if !ll.is_finite() {
                return Err(Error::NonFinite {
                    what: "GMM log-likelihood".into(),
                    at: format!("EM iteration {}", self.log_likelihoods.len()),
                    value: ll,
                });
            }
            self.log_likelihoods.push(ll);
            if ll - prevll < config.rel_tol * prevll.abs() {
                break;
            }
            prevll = ll;
            // Responsibilities r_ik, their column sums (the clusters' masses), then per-cluster
            // normalized weights w_ik = r_ik / Σ_i r_ik.
            let mut total = 0.0;
            for c in 0..k {
                let mut sum = 0.0;
                for (v, &i) in post.weight[c].iter_mut().zip(&post.active[c]) {
                    *v /= row_sum[i];
                    sum += *v;
                }
                self.logmass[c] = sum;
                total += sum;
            }
            let min_mass = (1.0 / k as f64) * 1e-4;
            for c in 0..k {
                let mass = self.logmass[c];
                // A cluster whose posterior is all below R_SKIP has mass 0: keep its log finite
                // (as GPS's log-domain sums do) so no −∞ enters the next E-step.
                self.logmass[c] = (mass / total).ln().max(LOG_MASS_FLOOR);
                // Reboot clusters that lost their mass: refit them to all points equally (GPS).
                post.reboot[c] = mass / total < min_mass;
                if !post.reboot[c] {
                    let inv = 1.0 / mass;
                    for v in post.weight[c].iter_mut() {
                        *v *= inv;
                    }
                }
            }
            self.mstep(data, &post, &mut buf, &mut uniform, config.reg)?;
        }
        Ok(())
    }

    /// k-means++ seeding, five Lloyd steps, then each cluster's mean and covariance (falling back
    /// to the global covariance for clusters with fewer than two points), uniform mass.
    fn init_kmeans(&mut self, data: &DMatrix<f64>, k: usize, config: &GmmConfig) -> Result<()> {
        let (n, d) = data.shape();
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
        let mut centers = DMatrix::zeros(k, d);
        centers.row_mut(0).copy_from(&data.row(rng.random_range(0..n)));
        let mut d2 = vec![f64::INFINITY; n];
        for c in 1..k {
            for (i, di) in d2.iter_mut().enumerate() {
                *di = di.min((data.row(i) - centers.row(c - 1)).norm_squared());
            }
            let tot: f64 = d2.iter().sum();
            let pick = if tot > 0.0 {
                let mut r = rng.random_range(0.0..tot);
                d2.iter()
                    .position(|&v| {
                        r -= v;
                        r < 0.0
                    })
                    .unwrap_or(n - 1)
            } else {
                rng.random_range(0..n)
            };
            centers.row_mut(c).copy_from(&data.row(pick));
        }
        let sqn: Vec<f64> = (0..n).map(|i| data.row(i).norm_squared()).collect();
        let mut g = DMatrix::zeros(n, k);
        let mut assign = vec![0usize; n];
        for _ in 0..5 {
            // ‖x − c‖² = ‖x‖² − 2 x·c + ‖c‖², with x·c from one product.
            mm(fm_mut(&mut g), false, 1.0, fm(data), fm(&centers).transpose());
            let cn: Vec<f64> = (0..k).map(|c| centers.row(c).norm_squared()).collect();
            for i in 0..n {
                let mut best = (f64::INFINITY, 0);
                for c in 0..k {
                    let v = sqn[i] - 2.0 * g[(i, c)] + cn[c];
                    if v < best.0 {
                        best = (v, c);
                    }
                }
                assign[i] = best.1;
            }
            let mut counts = vec![0usize; k];
            let mut sums = DMatrix::zeros(k, d);
            for i in 0..n {
                counts[assign[i]] += 1;
                let mut r = sums.row_mut(assign[i]);
                r += data.row(i);
            }
            for c in 0..k {
                if counts[c] > 0 {
                    centers.row_mut(c).copy_from(&(sums.row(c) / counts[c] as f64));
                }
            }
        }
        let global_mu: DVector<f64> = data.row_sum().transpose() / n as f64;
        let global = scatter(data, &global_mu) / n as f64;
        self.mu.clear();
        self.sigma.clear();
        for c in 0..k {
            let members: Vec<usize> = (0..n).filter(|&i| assign[i] == c).collect();
            if members.len() < 2 {
                self.mu.push(centers.row(c).transpose());
                self.sigma.push(&global + DMatrix::identity(d, d) * config.reg);
            } else {
                let sub = data.select_rows(&members);
                let m: DVector<f64> = sub.row_sum().transpose() / members.len() as f64;
                let s = scatter(&sub, &m) / members.len() as f64 + DMatrix::identity(d, d) * config.reg;
                self.mu.push(m);
                self.sigma.push(s);
            }
        }
        self.logmass = vec![-(k as f64).ln(); k];
        self.chol_inv = vec![DMatrix::zeros(d, d); k];
        self.half_logdet = vec![0.0; k];
        self.center = global_mu;
        self.same_as = (0..k).collect();
        self.refresh_factors()
    }

    /// Recomputes L_k⁻¹, ½ log det Σ_k and the E-step coefficients.
    fn refresh_factors(&mut self) -> Result<()> {
        let d = self.mu[0].len();
        let mut l = DMatrix::zeros(d, d);
        for c in 0..self.sigma.len() {
            let j = self.same_as[c];
            if j != c {
                self.half_logdet[c] = self.half_logdet[j];
                let (a, b) = self.chol_inv.split_at_mut(c);
                b[0].copy_from(&a[j]);
                continue;
            }
            // The panel factorization and the column-axpy inverse (`I L⁻¹`) vectorize; the
            // textbook loops they replace read rows with stride D (3.3 → 1.7 ms per M-step at
            // K = 50, D = 59). Both read the lower triangle only.
            l.copy_from(&self.sigma[c]);
            if !cholesky_partial_strided(l.as_mut_slice(), d, d, d) {
                return Err(Error::NotPositiveDefinite { what: format!("GMM covariance of cluster {c}") });
            }
            self.half_logdet[c] = (0..d).map(|i| l[(i, i)].ln()).sum();
            let inv = &mut self.chol_inv[c];
            inv.fill_with_identity();
            solve_right_lower_in_place(inv.as_mut_slice(), d, l.as_slice(), d, d);
        }
        self.refresh_coefs();
        Ok(())
    }

    /// The columns of `coef` from the factors, the means and the centre.
    fn refresh_coefs(&mut self) {
        let (k, d) = (self.mu.len(), self.mu[0].len());
        let fw = lifted_width(d);
        self.coef_col.clear();
        let mut uniq = Vec::with_capacity(k);
        for c in 0..k {
            let j = self.same_as[c];
            if j == c {
                self.coef_col.push(uniq.len());
                uniq.push(c);
            } else {
                let col = self.coef_col[j];
                self.coef_col.push(col);
            }
        }
        if self.coef.shape() != (fw, uniq.len()) {
            self.coef = DMatrix::zeros(fw, uniq.len());
        }
        let mut p = DMatrix::zeros(d, d);
        let mut mt = DVector::zeros(d);
        let mut pm = DVector::zeros(d);
        for (u, &c) in uniq.iter().enumerate() {
            // P = L⁻ᵀ L⁻¹
            mm(fm_mut(&mut p), false, 1.0, fm(&self.chol_inv[c]).transpose(), fm(&self.chol_inv[c]));
            mt.copy_from(&self.mu[c]);
            mt -= &self.center;
            pm.gemv(1.0, &p, &mt, 0.0);
            let col = &mut self.coef.as_mut_slice()[u * fw..(u + 1) * fw];
            let mut f = 0;
            for l in 0..d {
                col[f] = p[(l, l)];
                for j in l + 1..d {
                    col[f + j - l] = p[(j, l)] + p[(l, j)];
                }
                f += d - l;
            }
            for j in 0..d {
                col[f + j] = -2.0 * pm[j];
            }
            col[f + d] = mt.dot(&pm);
        }
    }

    /// `logobs[i, k] = log π_k + log N(x_i; μ_k, Σ_k)` from the points `xt` centred at
    /// `self.center` (`[n, D]`), lifted [`lift_rows`] rows at a time into `lifted` (scratch of
    /// [`lift_scratch`]); `dist` is scratch for the squared distances of the distinct clusters,
    /// `[n, columns of coef]`.
    fn estep_lifted(&self, xt: &DMatrix<f64>, lifted: &mut [f64], dist: &mut DMatrix<f64>, logobs: &mut DMatrix<f64>) {
        let (n, d) = xt.shape();
        let fw = lifted_width(d);
        let cst = 0.5 * d as f64 * (2.0 * std::f64::consts::PI).ln();
        if dist.shape() != (n, self.coef.ncols()) {
            *dist = DMatrix::zeros(n, self.coef.ncols());
        }
        let block = lift_rows(d);
        let mut dv = fm_mut(dist);
        for r0 in (0..n).step_by(block) {
            let b = block.min(n - r0);
            lift_block(xt, r0, b, &mut lifted[..b * fw]);
            let phi = MatRef::from_column_major_slice(&lifted[..b * fw], b, fw);
            mm(dv.as_mut().subrows_mut(r0, b), false, 1.0, phi, fm(&self.coef));
        }
        for c in 0..self.mu.len() {
            let base = self.logmass[c] - self.half_logdet[c] - cst;
            let u = self.coef_col[c];
            let (src, dst) = (&dist.as_slice()[u * n..(u + 1) * n], &mut logobs.as_mut_slice()[c * n..(c + 1) * n]);
            for (o, v) in dst.iter_mut().zip(src) {
                // Round-off can leave a tiny negative squared distance.
                *o = base - 0.5 * v.max(0.0);
            }
        }
    }

    /// Weighted means and covariances from the normalized sparse posterior, skipping weights
    /// ≤ [`W_SKIP`]; `buf` is `N·D` scratch.
    ///
    /// Rebooted clusters all get the equal-weight fit, computed once per
    /// [`update`](Self::update) into `uniform` and shared (with their factors).
    fn mstep(
        &mut self,
        data: &DMatrix<f64>,
        post: &Posterior,
        buf: &mut [f64],
        uniform: &mut Option<(DVector<f64>, DMatrix<f64>)>,
        reg: f64,
    ) -> Result<()> {
        let (n, d) = data.shape();
        let x = data.as_slice();
        let mut idx: Vec<usize> = Vec::with_capacity(n);
        let mut wsel: Vec<f64> = Vec::with_capacity(n);
        let mut sw: Vec<f64> = Vec::with_capacity(n);
        let mut first_reboot = None;
        let uw = 1.0 / n as f64;
        for c in 0..self.mu.len() {
            self.same_as[c] = c;
            if post.reboot[c] {
                let (mu, sigma) = uniform.get_or_insert_with(|| {
                    let mu: DVector<f64> = data.row_sum().transpose() * uw;
                    let mut sigma = scatter(data, &mu) * uw;
                    symmetrize(&mut sigma);
                    for i in 0..d {
                        sigma[(i, i)] += reg;
                    }
                    (mu, sigma)
                });
                self.mu[c].copy_from(mu);
                self.sigma[c].copy_from(sigma);
                self.same_as[c] = *first_reboot.get_or_insert(c);
                continue;
            }
            idx.clear();
            wsel.clear();
            for (&i, &w) in post.active[c].iter().zip(&post.weight[c]) {
                if w > W_SKIP {
                    idx.push(i);
                    wsel.push(w);
                }
            }
            let m = idx.len();
            let mu = &mut self.mu[c];
            for j in 0..d {
                let col = &x[j * n..(j + 1) * n];
                mu[j] = idx.iter().zip(&wsel).map(|(&i, w)| w * col[i]).sum();
            }
            sw.clear();
            sw.extend(wsel.iter().map(|w| w.sqrt()));
            // Rows √w_i (x_i − μ) of the active points, column-major [m, D].
            for j in 0..d {
                let (col, mj) = (&x[j * n..(j + 1) * n], mu[j]);
                for ((o, &i), s) in buf[j * m..(j + 1) * m].iter_mut().zip(&idx).zip(&sw) {
                    *o = (col[i] - mj) * s;
                }
            }
            let sigma = &mut self.sigma[c];
            scatter_rows(&buf[..m * d], m, d, sigma);
            symmetrize(sigma);
            for i in 0..d {
                sigma[(i, i)] += reg;
            }
        }
        self.refresh_factors()
    }

    /// [`inference`](Self::inference) for each run of `group` consecutive rows of `pts` (the
    /// dynamics fit's N samples at each of T steps), with one E-step over all rows and the
    /// mixture moments of all groups as one product `W [G, K] × [K, D²]`.
    pub(crate) fn inference_groups(&self, pts: &DMatrix<f64>, group: usize) -> Result<Vec<NiwPrior>> {
        let logobs = self.logobs(pts)?;
        let (n, k) = logobs.shape();
        if group == 0 || !n.is_multiple_of(group) {
            return Err(Error::InvalidArgument(format!("{n} query points do not split into groups of {group}")));
        }
        let d = self.mu[0].len();
        let g = n / group;
        let (mut rmax, mut lse) = (vec![0.0; n], vec![0.0; n]);
        row_logsumexp(logobs.as_slice(), n, k, &mut rmax, &mut lse);
        // wts[j, c] = mean over group j's rows of the posterior of cluster c (GPS `clusterwts`).
        let mut wts = DMatrix::zeros(g, k);
        let mut col = vec![0.0; group];
        let ln_group = (group as f64).ln();
        for c in 0..k {
            let lc = &logobs.as_slice()[c * n..(c + 1) * n];
            for j in 0..g {
                for (o, r) in col.iter_mut().zip(j * group..(j + 1) * group) {
                    *o = lc[r] - lse[r];
                }
                // Weights below e^R_SKIP are dropped (flushed to 0 rather than carried as
                // subnormals, which would slow every product they enter).
                let lw = logsumexp_sparse(&col) - ln_group;
                let e = lw.max(R_SKIP).exp();
                wts[(j, c)] = if lw > R_SKIP { e } else { 0.0 };
            }
        }
        // Moments about the centre o: Σ_j = Σ_c w_c (Σ_c + a_c a_cᵀ) − ā(μ−o)ᵀ − (μ−o)āᵀ + s(μ−o)(μ−o)ᵀ
        // with a_c = μ_c − o, ā = Σ_c w_c a_c, s = Σ_c w_c (= 1 up to rounding), μ = Σ_c w_c μ_c.
        let mut means = DMatrix::zeros(k, d);
        let mut second = DMatrix::zeros(k, d * d);
        for c in 0..k {
            let a = &self.mu[c] - &self.center;
            means.row_mut(c).copy_from(&self.mu[c].transpose());
            let mut s = self.sigma[c].clone();
            s.ger(1.0, &a, &a, 1.0);
            second.row_mut(c).copy_from_slice(s.as_slice());
        }
        let mut mu_all = DMatrix::zeros(g, d);
        mm(fm_mut(&mut mu_all), false, 1.0, fm(&wts), fm(&means));
        let mut sig_all = DMatrix::zeros(g, d * d);
        mm(fm_mut(&mut sig_all), false, 1.0, fm(&wts), fm(&second));
        let nf = self.n_fit as f64;
        let n0 = (nf - 2.0 - d as f64) / nf;
        (0..g)
            .map(|j| {
                let s: f64 = wts.row(j).sum();
                let mu0: DVector<f64> = mu_all.row(j).transpose();
                let dm = &mu0 - &self.center;
                let abar = &mu0 - &self.center * s;
                let mut phi = DMatrix::from_iterator(d, d, sig_all.row(j).iter().copied());
                phi.ger(-1.0, &abar, &dm, 1.0);
                phi.ger(-1.0, &dm, &abar, 1.0);
                phi.ger(s, &dm, &dm, 1.0);
                symmetrize(&mut phi);
                Ok(NiwPrior { mu0, phi, m: 1.0, n0 })
            })
            .collect()
    }

    /// `log p(x_i)` summed over the rows of `data`.
    pub fn log_likelihood(&self, data: &DMatrix<f64>) -> Result<f64> {
        let logobs = self.logobs(data)?;
        Ok((0..data.nrows()).map(|i| logsumexp(logobs.row(i).transpose().as_slice())).sum())
    }

    fn logobs(&self, pts: &DMatrix<f64>) -> Result<DMatrix<f64>> {
        if self.mu.is_empty() {
            return Err(Error::InvalidArgument("the GMM has not been fitted yet; call update first".into()));
        }
        let d = self.mu[0].len();
        if pts.ncols() != d {
            return Err(Error::dim("GMM query point dimension", pts.ncols(), d));
        }
        check_finite("GMM query points", pts.as_slice())?;
        let n = pts.nrows();
        let mut logobs = DMatrix::zeros(n, self.mu.len());
        let mut xt = DMatrix::zeros(n, d);
        center_into(pts, &self.center, &mut xt);
        let mut lifted = vec![0.0; lift_scratch(n, d)];
        self.estep_lifted(&xt, &mut lifted, &mut DMatrix::zeros(0, 0), &mut logobs);
        Ok(logobs)
    }

    /// GPS `clusterwts`: the log cluster posterior averaged over the rows of `pts`, `[K]`.
    pub fn cluster_log_weights(&self, pts: &DMatrix<f64>) -> Result<Vec<f64>> {
        let logobs = self.logobs(pts)?;
        let (n, k) = logobs.shape();
        let mut logw = DMatrix::zeros(n, k);
        for i in 0..n {
            let row: Vec<f64> = logobs.row(i).iter().copied().collect();
            let l = logsumexp(&row);
            for c in 0..k {
                logw[(i, c)] = row[c] - l;
            }
        }
        Ok((0..k).map(|c| logsumexp(logw.column(c).as_slice()) - (n as f64).ln()).collect())
    }

    /// GPS `moments`: mean and covariance of the mixture with weights `exp(logwts)`:
    /// `μ = Σ w_k μ_k`, `Σ = Σ w_k (Σ_k + (μ_k − μ)(μ_k − μ)ᵀ)`.
    pub fn moments(&self, logwts: &[f64]) -> Result<(DVector<f64>, DMatrix<f64>)> {
        if self.mu.is_empty() {
            return Err(Error::InvalidArgument("the GMM has not been fitted yet; call update first".into()));
        }
        if logwts.len() != self.mu.len() {
            return Err(Error::dim("GMM moment weights", logwts.len(), self.mu.len()));
        }
        let d = self.mu[0].len();
        let wts: Vec<f64> = logwts.iter().map(|l| l.exp()).collect();
        let mut mu = DVector::zeros(d);
        for (m, w) in self.mu.iter().zip(&wts) {
            mu.axpy(*w, m, 1.0);
        }
        let mut sigma = DMatrix::zeros(d, d);
        for ((m, s), w) in self.mu.iter().zip(&self.sigma).zip(&wts) {
            let diff = m - &mu;
            add_scaled(&mut sigma, *w, s);
            sigma.ger(*w, &diff, &diff, 1.0);
        }
        Ok((mu, sigma))
    }

    /// GPS `inference`: the NIW prior for the points `pts` — the mixture moments under their
    /// averaged cluster posterior, `m = 1`, `n0 = (N − 2 − D)/N` with N the number of fitted
    /// points (GPS normalizes both by N). Φ is the plain mixture covariance here (the caller
    /// multiplies by the strength-scaled m).
    pub fn inference(&self, pts: &DMatrix<f64>) -> Result<NiwPrior> {
        let logwts = self.cluster_log_weights(pts)?;
        let (mu0, phi) = self.moments(&logwts)?;
        let nf = self.n_fit as f64;
        let n0 = (nf - 2.0 - mu0.len() as f64) / nf;
        Ok(NiwPrior { mu0, phi, m: 1.0, n0 })
    }
}

/// `Σ_i (x_i − μ)(x_i − μ)ᵀ` over the rows of `data`.
fn scatter(data: &DMatrix<f64>, mu: &DVector<f64>) -> DMatrix<f64> {
    let mut c = data.clone();
    for mut r in c.row_iter_mut() {
        r -= mu.transpose();
    }
    let d = data.ncols();
    let mut s = DMatrix::zeros(d, d);
    scatter_rows(c.as_slice(), c.nrows(), d, &mut s);
    s
}

/// `out ← Aᵀ A` for the column-major `[m, d]` slice `a` (any m, including 0).
fn scatter_rows(a: &[f64], m: usize, d: usize, out: &mut DMatrix<f64>) {
    let av = MatRef::from_column_major_slice(a, m, d);
    mm(fm_mut(out), false, 1.0, av.transpose(), av);
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_distr::{Distribution, StandardNormal};

    fn blobs(centers: &[[f64; 3]], per: usize, sd: f64, seed: u64) -> DMatrix<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n = centers.len() * per;
        DMatrix::from_fn(n, 3, |i, j| {
            let z: f64 = StandardNormal.sample(&mut rng);
            centers[i % centers.len()][j] + sd * z
        })
    }

    #[test]
    fn em_recovers_separated_means_and_likelihood_never_decreases() {
        let centers = [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 5.0]];
        let data = blobs(&centers, 200, 0.5, 4);
        let mut g = Gmm::new();
        let config = GmmConfig { rel_tol: 1e-12, ..Default::default() };
        g.update(&data, 3, &config).unwrap();
        for c in &centers {
            let c = DVector::from_column_slice(c);
            let best = g.means().iter().map(|m| (m - &c).norm()).fold(f64::INFINITY, f64::min);
            assert!(best < 0.15, "no GMM mean within 0.15 of {c}: means {:?}", g.means());
        }
        for w in g.weights() {
            assert!((w - 1.0 / 3.0).abs() < 0.02, "weights {:?}", g.weights());
        }
        let ll = g.log_likelihoods();
        assert!(ll.len() >= 2);
        for p in ll.windows(2) {
            assert!(p[1] >= p[0] - 1e-8 * p[0].abs(), "log-likelihood decreased: {ll:?}");
        }
        // Covariances near sd² I.
        for s in g.covariances() {
            assert!((s - DMatrix::identity(3, 3) * 0.25).amax() < 0.08, "{s}");
        }
    }

    #[test]
    fn em_likelihood_is_monotone_from_a_poor_start() {
        // Overlapping clusters and more components than blobs: EM has work to do.
        let data = blobs(&[[0.0, 0.0, 0.0], [1.5, 0.5, 0.0]], 150, 1.0, 5);
        let mut g = Gmm::new();
        g.update(&data, 4, &GmmConfig { rel_tol: 1e-12, max_iterations: 60, ..Default::default() }).unwrap();
        let ll = g.log_likelihoods();
        assert!(ll.len() > 5, "{ll:?}");
        for p in ll.windows(2) {
            assert!(p[1] >= p[0] - 1e-8 * p[0].abs(), "log-likelihood decreased: {ll:?}");
        }
        let direct = g.log_likelihood(&data).unwrap();
        assert!(direct >= *ll.last().unwrap() - 1e-6);
    }

    #[test]
    fn lifted_estep_and_grouped_inference_match_the_direct_formulas() {
        let data = blobs(&[[0.0, 0.0, 0.0], [4.0, 1.0, -2.0], [1.0, 5.0, 3.0]], 60, 0.7, 7);
        let mut g = Gmm::new();
        g.update(&data, 3, &GmmConfig::default()).unwrap();
        // log π_k + log N(x; μ_k, Σ_k) from an explicit inverse.
        let pts = data.rows(0, 12).into_owned();
        let logobs = g.logobs(&pts).unwrap();
        for c in 0..3 {
            let inv = g.covariances()[c].clone().try_inverse().unwrap();
            let ld = g.covariances()[c].determinant().ln();
            for i in 0..12 {
                let r = pts.row(i).transpose() - &g.means()[c];
                let want =
                    g.log_weights()[c] - 0.5 * (r.dot(&(&inv * &r)) + ld + 3.0 * (2.0 * std::f64::consts::PI).ln());
                assert!((logobs[(i, c)] - want).abs() < 1e-9 * want.abs().max(1.0), "{} vs {want}", logobs[(i, c)]);
            }
        }
        let grouped = g.inference_groups(&pts, 4).unwrap();
        for (j, p) in grouped.iter().enumerate() {
            let q = g.inference(&pts.rows(4 * j, 4).into_owned()).unwrap();
            assert!((&p.mu0 - &q.mu0).amax() < 1e-12 && (&p.phi - &q.phi).amax() < 1e-10, "group {j}");
            assert_eq!((p.m, p.n0), (q.m, q.n0));
        }
        assert!(g.inference_groups(&pts, 5).is_err());
    }

    /// GPS's EM as written (dense posterior, explicit inverses, no skipping), from the same
    /// start, for `iters` iterations: the log-likelihoods and the final parameters.
    fn dense_em(
        g0: &Gmm,
        data: &DMatrix<f64>,
        iters: usize,
        reg: f64,
    ) -> (Vec<f64>, Vec<DVector<f64>>, Vec<DMatrix<f64>>) {
        let (n, d) = data.shape();
        let k = g0.num_clusters();
        let (mut mu, mut sigma, mut logmass) = (g0.mu.clone(), g0.sigma.clone(), g0.logmass.clone());
        let cst = 0.5 * d as f64 * (2.0 * std::f64::consts::PI).ln();
        let mut lls = Vec::new();
        for _ in 0..iters {
            let mut logobs = DMatrix::zeros(n, k);
            for c in 0..k {
                let inv = sigma[c].clone().try_inverse().unwrap();
                let half_logdet = 0.5 * sigma[c].determinant().ln();
                for i in 0..n {
                    let r = data.row(i).transpose() - &mu[c];
                    logobs[(i, c)] = logmass[c] - half_logdet - cst - 0.5 * r.dot(&(&inv * &r));
                }
            }
            let lse: Vec<f64> = (0..n).map(|i| logsumexp(logobs.row(i).transpose().as_slice())).collect();
            lls.push(lse.iter().sum());
            let mut w = DMatrix::from_fn(n, k, |i, c| (logobs[(i, c)] - lse[i]).exp());
            let mass: Vec<f64> = (0..k).map(|c| w.column(c).sum()).collect();
            let total: f64 = mass.iter().sum();
            for c in 0..k {
                logmass[c] = (mass[c] / total).ln();
                let col = if mass[c] / total < 1e-4 / k as f64 {
                    DVector::from_element(n, 1.0 / n as f64)
                } else {
                    w.column(c) / mass[c]
                };
                w.set_column(c, &col);
                mu[c] = data.transpose() * w.column(c);
                let mut s = DMatrix::zeros(d, d);
                for i in 0..n {
                    let r = data.row(i).transpose() - &mu[c];
                    s.ger(w[(i, c)], &r, &r, 1.0);
                }
                sigma[c] = s + DMatrix::identity(d, d) * reg;
            }
        }
        (lls, mu, sigma)
    }

    #[test]
    fn blocked_lifted_sparse_em_matches_the_dense_formulas() {
        // D = 20: 231 lifted features, 380 rows per block, so the 1,200 points take 4 blocks.
        let (n, d, k) = (1200, 20, 6);
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut normal = || -> f64 { StandardNormal.sample(&mut rng) };
        let centers: Vec<Vec<f64>> = (0..4).map(|_| (0..d).map(|_| 3.0 * normal()).collect()).collect();
        let data = DMatrix::from_fn(n, d, |i, j| centers[i % 4][j] + (0.5 + 0.1 * j as f64) * normal());
        assert!(n > lift_rows(d) * 3, "the test must cover several blocks");
        let mut g = Gmm::new();
        g.update(&data, k, &GmmConfig { max_iterations: 2, ..Default::default() }).unwrap();
        let start = g.clone();
        let iters = 8;
        g.update(&data, k, &GmmConfig { max_iterations: iters, rel_tol: f64::NEG_INFINITY, ..Default::default() })
            .unwrap();
        let (lls, mu, sigma) = dense_em(&start, &data, iters, GmmConfig::default().reg);
        assert_eq!(g.log_likelihoods().len(), iters);
        for (a, b) in g.log_likelihoods().iter().zip(&lls) {
            assert!((a - b).abs() <= 1e-9 * b.abs(), "log-likelihood {a} vs dense {b}");
        }
        // The dense run did one more M-step than the last E-step the fit recorded: compare the
        // parameters after the same number of M-steps.
        for c in 0..k {
            assert!((&g.means()[c] - &mu[c]).amax() <= 1e-9 * mu[c].amax().max(1.0), "mean {c}");
            assert!((&g.covariances()[c] - &sigma[c]).amax() <= 1e-9 * sigma[c].amax().max(1.0), "covariance {c}");
        }
    }

    #[test]
    fn em_stops_on_a_small_relative_change() {
        let data = blobs(&[[0.0, 0.0, 0.0], [1.5, 0.5, 0.0]], 150, 1.0, 5);
        for rel_tol in [1e-3, 1e-4] {
            let mut g = Gmm::new();
            g.update(&data, 4, &GmmConfig { rel_tol, ..Default::default() }).unwrap();
            let ll = g.log_likelihoods();
            let n = ll.len();
            assert!((3..100).contains(&n), "{rel_tol}: {n} iterations");
            // Every earlier change was larger than the threshold; the last one was not.
            for p in ll[..n - 1].windows(2) {
                assert!(p[1] - p[0] >= rel_tol * p[0].abs(), "{rel_tol}: stopped late: {ll:?}");
            }
            assert!(ll[n - 1] - ll[n - 2] < rel_tol * ll[n - 2].abs(), "{rel_tol}: {ll:?}");
        }
    }

    #[test]
    fn bad_gmm_input_is_an_error() {
        let mut g = Gmm::new();
        let mut data = blobs(&[[0.0; 3]], 10, 1.0, 6);
        assert!(matches!(g.update(&data, 20, &GmmConfig::default()), Err(Error::TooFewSamples { .. })));
        data[(3, 1)] = f64::NAN;
        assert!(matches!(g.update(&data, 2, &GmmConfig::default()), Err(Error::NonFinite { .. })));
        assert!(g.inference(&DMatrix::zeros(1, 3)).is_err());
    }
}
