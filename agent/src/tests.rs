//! Verification of the numerics against independent references: Riccati, Monte Carlo, known
//! dynamics, the KL target.

use nalgebra::{DMatrix, DVector};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::cost::{QuadraticCost, TrajCost};
use crate::dynamics::{
    DynamicsFitConfig, DynamicsPriorGmm, DynamicsPriorGmmConfig, LinearGaussianDynamics, fit_dynamics,
};
use crate::error::Error;
use crate::policy::LinearGaussianPolicy;
use crate::sample::SampleSet;
use crate::traj_opt::lqr::{BackwardOptions, LqrWorkspace, backward_into};
use crate::traj_opt::{TrajOptConfig, TrajOptLqr, backward, estimate_cost, forward, traj_kl};

fn randn(rng: &mut ChaCha8Rng, r: usize, c: usize, s: f64) -> DMatrix<f64> {
    DMatrix::from_fn(r, c, |_, _| {
        let z: f64 = StandardNormal.sample(&mut *rng);
        s * z
    })
}

/// A random time-invariant LQ problem: dynamics, a PD quadratic cost model, a prior policy.
struct Lq {
    a: DMatrix<f64>,
    b: DMatrix<f64>,
    c: DVector<f64>,
    w: DMatrix<f64>,
    dynamics: LinearGaussianDynamics,
    cost: TrajCost,
}

fn lq(horizon: usize, dx: usize, du: usize, seed: u64) -> Lq {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let a = DMatrix::identity(dx, dx) * 0.95 + randn(&mut rng, dx, dx, 0.05 / (dx as f64).sqrt());
    let b = randn(&mut rng, dx, du, 0.3 / (du as f64).sqrt());
    let c = randn(&mut rng, dx, 1, 0.05).column(0).into_owned();
    let w = DMatrix::identity(dx, dx) * 0.01;
    let x0mu = randn(&mut rng, dx, 1, 1.0).column(0).into_owned();
    let dynamics =
        LinearGaussianDynamics::time_invariant(horizon, &a, &b, &c, &w, x0mu, DMatrix::identity(dx, dx) * 0.1).unwrap();
    let dz = dx + du;
    let m = randn(&mut rng, dz, dz, 1.0);
    let cm = &m * m.transpose() / dz as f64 + DMatrix::identity(dz, dz) * 0.1;
    let cv = randn(&mut rng, dz, 1, 1.0).column(0).into_owned();
    let cost = TrajCost { cc: vec![0.0; horizon], cv: vec![cv; horizon], cm: vec![cm; horizon] };
    Lq { a, b, c, w, dynamics, cost }
}

/// The finite-horizon discrete-time Riccati recursion for `x' = A x + B u + c` and the cost
/// `½ zᵀ C z + gᵀ z` (per step, possibly different), written with explicit inverses:
/// returns (K_t, k_t, Q_uu,t).
fn riccati(lq: &Lq, cm: &[DMatrix<f64>], cv: &[DVector<f64>]) -> Vec<(DMatrix<f64>, DVector<f64>, DMatrix<f64>)> {
    let (dx, du) = (lq.b.nrows(), lq.b.ncols());
    let horizon = cm.len();
    let mut s = DMatrix::<f64>::zeros(dx, dx);
    let mut sv = DVector::<f64>::zeros(dx);
    let mut out = vec![(DMatrix::zeros(0, 0), DVector::zeros(0), DMatrix::zeros(0, 0)); horizon];
    for t in (0..horizon).rev() {
        let q = cm[t].view((0, 0), (dx, dx));
        let n = cm[t].view((0, dx), (dx, du));
        let r = cm[t].view((dx, dx), (du, du));
        let (qx, qu) = (cv[t].rows(0, dx), cv[t].rows(dx, du));
        let quu = r + lq.b.transpose() * &s * &lq.b;
        let qux = n.transpose() + lq.b.transpose() * &s * &lq.a;
        let next = &sv + &s * &lq.c;
        let qu_full = qu + lq.b.transpose() * &next;
        let inv = quu.clone().try_inverse().unwrap();
        let k = -&inv * &qux;
        let kb = -&inv * &qu_full;
        let s_new = q + lq.a.transpose() * &s * &lq.a + qux.transpose() * &k;
        sv = qx + lq.a.transpose() * &next + qux.transpose() * &kb;
        s = (&s_new + s_new.transpose()) * 0.5;
        out[t] = (k, kb, quu);
    }
    out
}

fn rel(a: &DMatrix<f64>, b: &DMatrix<f64>) -> f64 {
    (a - b).norm() / b.norm().max(1e-300)
}

#[test]
fn lqr_without_kl_limit_equals_the_riccati_solution() {
    let (horizon, dx, du) = (30, 6, 3);
    let p = lq(horizon, dx, du, 10);
    let prev = LinearGaussianPolicy::constant(horizon, dx, &[0.0; 3], 1.0).unwrap();
    let reference = riccati(&p, &p.cost.cm, &p.cost.cv);
    // ν = 0 and η → 0: plain LQR (the prior term is O(η) relative to the cost).
    let (plain, eta) = backward(&prev, &p.dynamics, &p.cost, 1e-13, 0.0).unwrap();
    assert_eq!(eta, 1e-13);
    // ν = 1, η = 0: unconstrained MaxEnt LQR.
    let (maxent, _) = backward(&prev, &p.dynamics, &p.cost, 0.0, 1.0).unwrap();
    for t in 0..horizon {
        let (k, kb, quu) = &reference[t];
        let kb = DMatrix::from_column_slice(du, 1, kb.as_slice());
        for (name, pol) in [("ν=0", &plain), ("ν=1", &maxent)] {
            let e = rel(pol.gain(t), k);
            assert!(e < 1e-8, "{name} K_{t} differs from Riccati by {e:e} (relative)");
            let b = DMatrix::from_column_slice(du, 1, pol.bias(t).as_slice());
            let e = rel(&b, &kb);
            assert!(e < 1e-8, "{name} k_{t} differs from Riccati by {e:e} (relative)");
        }
        // MaxEnt covariance is the inverse of the Riccati Q_uu.
        let e = rel(maxent.covar(t), &quu.clone().try_inverse().unwrap());
        assert!(e < 1e-10, "Σ_{t} ≠ Q_uu⁻¹ (relative error {e:e})");
        // ν = 0 covariance shrinks with η: Σ = η · Q_uu⁻¹ to first order.
        assert!(plain.covar(t).norm() < 1e-11, "ν=0 Σ_{t} = {}", plain.covar(t));
    }
}

#[test]
fn maxent_backward_pass_is_lqr_on_the_augmented_cost() {
    // With η > 0 the backward pass must equal Riccati on (C + η·quad(−log p̂))/(η + ν), and
    // Σ_t must equal that problem's Q_uu⁻¹.
    let (horizon, dx, du) = (20, 5, 2);
    let p = lq(horizon, dx, du, 11);
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let gain: Vec<_> = (0..horizon).map(|_| randn(&mut rng, du, dx, 0.3)).collect();
    let bias: Vec<_> = (0..horizon).map(|_| randn(&mut rng, du, 1, 0.5).column(0).into_owned()).collect();
    let covar: Vec<_> = (0..horizon)
        .map(|_| {
            let m = randn(&mut rng, du, du, 0.5);
            &m * m.transpose() + DMatrix::identity(du, du) * 0.2
        })
        .collect();
    let prev = LinearGaussianPolicy::new(gain, bias, covar).unwrap();
    let (eta, nu) = (0.7, 1.0);
    let mut cm = Vec::new();
    let mut cv = Vec::new();
    for t in 0..horizon {
        let (k, kb, pr) = (prev.gain(t), prev.bias(t), prev.inv_covar(t));
        // −log p̂(u|x) = ½ (u − Kx − k)ᵀ P (u − Kx − k) + const, z = [x; u]: u − Kx − k = E z − k.
        let mut e = DMatrix::zeros(du, dx + du);
        e.view_mut((0, 0), (du, dx)).copy_from(&(-k));
        e.view_mut((0, dx), (du, du)).copy_from(&DMatrix::identity(du, du));
        let quad = e.transpose() * pr * &e;
        let lin = -(e.transpose() * pr * kb);
        cm.push((&p.cost.cm[t] + quad * eta) / (eta + nu));
        cv.push((&p.cost.cv[t] + lin * eta) / (eta + nu));
    }
    let reference = riccati(&p, &cm, &cv);
    let mut ws = LqrWorkspace::new(horizon, dx, du);
    ws.set_prior(&prev);
    let mut out = LinearGaussianPolicy::zeroed(horizon, dx, du);
    let used =
        backward_into(&p.dynamics, &p.cost, eta, BackwardOptions { nu, del0: 1e-4, max_eta: 1e16 }, &mut ws, &mut out)
            .unwrap();
    assert_eq!(used, eta);
    for t in 0..horizon {
        let (k, kb, quu) = &reference[t];
        assert!(rel(out.gain(t), k) < 1e-9, "K_{t}");
        assert!((out.bias(t) - kb).norm() / kb.norm() < 1e-9, "k_{t}");
        assert!(rel(ws.quu(t), quu) < 1e-10, "Q_uu at {t}");
        let id = out.covar(t) * ws.quu(t);
        assert!((id - DMatrix::identity(du, du)).norm() < 1e-10, "Σ_{t} Q_uu ≠ I");
        assert!(rel(out.inv_covar(t), quu) < 1e-10);
    }
}

/// Samples trajectories of `policy` under the true dynamics of `p`; returns flat (states, actions).
fn simulate(p: &Lq, policy: &LinearGaussianPolicy, n: usize, seed: u64) -> SampleSet {
    let (horizon, dx, du) = (policy.horizon(), policy.dx(), policy.du());
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let l0 = crate::linalg::cholesky(&p.dynamics.x0sigma).unwrap();
    let lw = crate::linalg::cholesky(&p.w).unwrap();
    let mut states = Vec::with_capacity(n * (horizon + 1) * dx);
    let mut actions = Vec::with_capacity(n * horizon * du);
    for _ in 0..n {
        let mut x = &p.dynamics.x0mu + &l0 * randn(&mut rng, dx, 1, 1.0).column(0);
        for t in 0..horizon {
            let u = policy.gain(t) * &x + policy.bias(t) + policy.chol(t) * randn(&mut rng, du, 1, 1.0).column(0);
            states.extend(x.iter());
            actions.extend(u.iter());
            x = &p.a * &x + &p.b * &u + &p.c + &lw * randn(&mut rng, dx, 1, 1.0).column(0);
        }
        states.extend(x.iter());
    }
    SampleSet::new(n, horizon, dx, du, states, actions).unwrap()
}

fn random_policy(horizon: usize, dx: usize, du: usize, scale: f64, seed: u64) -> LinearGaussianPolicy {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let gain = (0..horizon).map(|_| randn(&mut rng, du, dx, scale)).collect();
    let bias = (0..horizon).map(|_| randn(&mut rng, du, 1, scale).column(0).into_owned()).collect();
    let covar = (0..horizon)
        .map(|_| {
            let m = randn(&mut rng, du, du, 0.4);
            &m * m.transpose() + DMatrix::identity(du, du) * 0.3
        })
        .collect();
    LinearGaussianPolicy::new(gain, bias, covar).unwrap()
}

#[test]
fn trajectory_kl_is_zero_to_itself_and_matches_monte_carlo() {
    let (horizon, dx, du) = (8, 3, 2);
    let p = lq(horizon, dx, du, 20);
    let new = random_policy(horizon, dx, du, 0.3, 21);
    let prev = random_policy(horizon, dx, du, 0.3, 22);
    let m = forward(&new, &p.dynamics).unwrap();
    let self_kl = traj_kl(&m, &new, &new).unwrap();
    assert!(self_kl.abs() < 1e-10, "KL(p‖p) = {self_kl:e}");

    let kl = traj_kl(&m, &new, &prev).unwrap();
    assert!(traj_kl(&m, &new, &random_policy(horizon - 1, dx, du, 0.3, 24)).is_err());
    let n = 20_000;
    let s = simulate(&p, &new, n, 23);
    let lr: Vec<f64> = (0..n)
        .map(|i| {
            new.log_likelihood(s.states(i), s.actions(i)).unwrap()
                - prev.log_likelihood(s.states(i), s.actions(i)).unwrap()
        })
        .collect();
    let mean = lr.iter().sum::<f64>() / n as f64;
    let se = (lr.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64 / n as f64).sqrt();
    assert!(
        (kl - mean).abs() < 3.0 * se || (kl - mean).abs() < 0.05 * kl,
        "closed-form KL {kl} vs Monte Carlo {mean} ± {se} (standard error)"
    );
    assert!(kl > 1.0, "the two controllers should differ: KL = {kl}");
}

#[test]
fn estimated_cost_matches_monte_carlo() {
    let (horizon, dx, du) = (8, 3, 2);
    let p = lq(horizon, dx, du, 30);
    let pol = random_policy(horizon, dx, du, 0.3, 31);
    let est: f64 = estimate_cost(&pol, &p.dynamics, &p.cost).unwrap().iter().sum();
    let n = 20_000;
    let s = simulate(&p, &pol, n, 32);
    let costs: Vec<f64> = (0..n)
        .map(|i| {
            (0..horizon)
                .map(|t| {
                    let z = DVector::from_iterator(dx + du, s.x(i, t).iter().chain(s.u(i, t)).copied());
                    p.cost.value(t, &z)
                })
                .sum()
        })
        .collect();
    let mean = costs.iter().sum::<f64>() / n as f64;
    let se = (costs.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64 / n as f64).sqrt();
    assert!((est - mean).abs() < 3.0 * se, "estimate_cost {est} vs Monte Carlo {mean} ± {se}");
}

#[test]
fn dynamics_fit_recovers_known_linear_dynamics() {
    let (horizon, dx, du) = (5, 3, 2);
    let p = lq(horizon, dx, du, 40);
    let pol = random_policy(horizon, dx, du, 0.3, 41);
    let s = simulate(&p, &pol, 400, 42);
    let d = fit_dynamics(&s, None, &DynamicsFitConfig::default()).unwrap();
    let mut f_true = DMatrix::zeros(dx, dx + du);
    f_true.columns_mut(0, dx).copy_from(&p.a);
    f_true.columns_mut(dx, du).copy_from(&p.b);
    for t in 0..horizon {
        let e = (&d.fm[t] - &f_true).amax();
        assert!(e < 0.05, "F_{t} off by {e} (max abs): fitted {} true {f_true}", d.fm[t]);
        assert!((&d.fv[t] - &p.c).amax() < 0.05, "f_{t}: {} vs {}", d.fv[t], p.c);
        assert!((&d.dyn_covar[t] - &p.w).amax() < 0.004, "Σ^dyn_{t}: {}", d.dyn_covar[t]);
    }
    assert!((&d.x0mu - &p.dynamics.x0mu).amax() < 0.1);
    let one = SampleSet::new(1, horizon, dx, du, s.states(0).to_vec(), s.actions(0).to_vec()).unwrap();
    assert!(matches!(fit_dynamics(&one, None, &DynamicsFitConfig::default()), Err(Error::TooFewSamples { .. })));
}

/// Mean squared one-step prediction error of `d` on `s`.
fn prediction_error(d: &LinearGaussianDynamics, s: &SampleSet) -> f64 {
    let (dx, du) = (s.dx(), s.du());
    let mut tot = 0.0;
    for n in 0..s.len() {
        for t in 0..s.horizon() {
            let z = DVector::from_iterator(dx + du, s.x(n, t).iter().chain(s.u(n, t)).copied());
            let pred = &d.fm[t] * z + &d.fv[t];
            tot += (pred - DVector::from_column_slice(s.x(n, t + 1))).norm_squared();
        }
    }
    tot / (s.len() * s.horizon()) as f64
}

#[test]
fn gmm_prior_improves_the_fit_from_five_samples_in_26_dimensions() {
    let (horizon, dx, du) = (20, 26, 7);
    let p = lq(horizon, dx, du, 50);
    // Earlier iterations ran other controllers on the same system.
    let earlier: Vec<_> =
        (0..2).map(|i| simulate(&p, &random_policy(horizon, dx, du, 0.1, 60 + i), 20, 70 + i)).collect();
    let current = random_policy(horizon, dx, du, 0.1, 80);
    let samples = simulate(&p, &current, 5, 81);
    let held_out = simulate(&p, &current, 20, 82);

    let config = DynamicsPriorGmmConfig { min_samples_per_cluster: 100, max_samples: 40, ..Default::default() };
    let mut prior = DynamicsPriorGmm::new(config);
    for s in &earlier {
        prior.update(s).unwrap();
    }
    prior.update(&samples).unwrap();
    assert_eq!(prior.num_trajectories(), 40);
    let fit = DynamicsFitConfig::default();
    let without = prediction_error(&fit_dynamics(&samples, None, &fit).unwrap(), &held_out);
    let with = prediction_error(&fit_dynamics(&samples, Some(&prior), &fit).unwrap(), &held_out);
    let noise = p.w.trace();
    assert!(
        with < 0.5 * without,
        "held-out one-step MSE with GMM prior {with:.5} should be well below without {without:.5} (noise floor {noise:.3})"
    );
}

#[test]
fn eta_search_lands_on_the_kl_target() {
    let (horizon, dx, du) = (100, 26, 7);
    let p = lq(horizon, dx, du, 90);
    let prev = LinearGaussianPolicy::constant(horizon, dx, &[0.0; 7], 1.0).unwrap();
    let mut solver = TrajOptLqr::new(TrajOptConfig::default(), horizon, dx, du);
    let r = solver.update(&prev, &p.dynamics, &p.cost, 1.0, 1.0).unwrap();
    assert_eq!(r.kl_target, 0.2 * 100.0);
    assert!(
        r.converged && (r.kl - r.kl_target).abs() < 0.1 * r.kl_target,
        "KL {} vs target {} after {} iterations (η = {:e})",
        r.kl,
        r.kl_target,
        r.iterations,
        r.eta
    );
    // The returned policy is the one the KL was measured on.
    let m = forward(&r.policy, &p.dynamics).unwrap();
    assert!((traj_kl(&m, &r.policy, &prev).unwrap() - r.kl).abs() < 1e-9 * r.kl);
    // And it lowered the expected cost.
    let before: f64 = estimate_cost(&prev, &p.dynamics, &p.cost).unwrap().iter().sum();
    let after: f64 = estimate_cost(&r.policy, &p.dynamics, &p.cost).unwrap().iter().sum();
    assert!(after < before, "expected cost {before} → {after}");
}

#[test]
fn indefinite_quu_raises_eta_or_fails_naming_the_step() {
    let (horizon, dx, du) = (1, 2, 2);
    let p = lq(horizon, dx, du, 100);
    let mut cost = p.cost.clone();
    let mut cm = DMatrix::identity(4, 4);
    cm.view_mut((2, 2), (2, 2)).copy_from(&(DMatrix::identity(2, 2) * -0.5));
    cost.cm[0] = cm;
    let prev = LinearGaussianPolicy::constant(horizon, dx, &[0.0; 2], 1.0).unwrap();
    // Q_uu = (−0.5 I + η I)/(η + 1): PD only for η > 0.5; η0 + 1e-4·2^k first exceeds it at k = 13.
    let (pol, eta) = backward(&prev, &p.dynamics, &cost, 1e-3, 1.0).unwrap();
    assert!((eta - (1e-3 + 1e-4 * 8192.0)).abs() < 1e-12, "η = {eta}");
    assert!(pol.covar(0).symmetric_eigenvalues().iter().all(|&l| l > 0.0));
    let mut ws = LqrWorkspace::new(horizon, dx, du);
    ws.set_prior(&prev);
    let mut out = LinearGaussianPolicy::zeroed(horizon, dx, du);
    let e = backward_into(
        &p.dynamics,
        &cost,
        1e-3,
        BackwardOptions { nu: 1.0, del0: 1e-4, max_eta: 0.3 },
        &mut ws,
        &mut out,
    )
    .unwrap_err();
    assert!(matches!(e, Error::IndefiniteQuu { t: 0, .. }), "{e}");
    assert!(e.to_string().contains("time step 0"), "{e}");
}

#[test]
fn bad_inputs_to_the_policy_step_are_errors() {
    let (horizon, dx, du) = (4, 3, 2);
    let p = lq(horizon, dx, du, 110);
    let prev = LinearGaussianPolicy::constant(horizon, dx, &[0.0; 2], 1.0).unwrap();
    let short = LinearGaussianPolicy::constant(horizon - 1, dx, &[0.0; 2], 1.0).unwrap();
    assert!(matches!(forward(&short, &p.dynamics), Err(Error::InvalidArgument(_))));
    let mut solver = TrajOptLqr::new(TrajOptConfig::default(), horizon, dx, du);
    let mut cost = p.cost.clone();
    cost.cv[2][1] = f64::NAN;
    let e = solver.update(&prev, &p.dynamics, &cost, 1.0, 1.0).unwrap_err();
    assert!(matches!(e, Error::NonFinite { .. }), "{e}");
    assert!(matches!(backward(&prev, &p.dynamics, &p.cost, 0.0, 0.0), Err(Error::InvalidArgument(_))));
    let wrong = QuadraticCost::diagonal(&[1.0; 4], &[1.0; 2], &[0.0; 4], &[0.0; 2]).unwrap();
    let s = simulate(&p, &prev, 2, 111);
    assert!(matches!(TrajCost::from_samples(&wrong, &s), Err(Error::InvalidArgument(_))));
    let mut bad = p.dynamics.clone();
    bad.fm[1][(0, 0)] = f64::NAN;
    assert!(LinearGaussianDynamics::new(bad.fm, bad.fv, bad.dyn_covar, bad.x0mu, bad.x0sigma).is_err());
}

#[test]
fn eta_search_without_maxent_lands_on_the_target_and_stops_when_the_constraint_is_inactive() {
    let (horizon, dx, du) = (50, 6, 2);
    let p = lq(horizon, dx, du, 91);
    let prev = LinearGaussianPolicy::constant(horizon, dx, &[0.0; 2], 1.0).unwrap();
    let config = TrajOptConfig { nu: 0.0, ..Default::default() };
    let mut solver = TrajOptLqr::new(config, horizon, dx, du);
    let r = solver.update(&prev, &p.dynamics, &p.cost, 1.0, 1.0).unwrap();
    assert!(r.converged && !r.inactive && (r.kl - r.kl_target).abs() < 0.1 * r.kl_target, "{:?}", (r.kl, r.eta));

    // From the MaxEnt optimum itself, a large KL budget is never used: the search must reach
    // min_eta and report the constraint inactive in a handful of iterations, not spend all 50.
    let mut maxent = TrajOptLqr::new(TrajOptConfig::default(), horizon, dx, du);
    let mut ws = LqrWorkspace::new(horizon, dx, du);
    ws.set_prior(&prev);
    let mut opt = LinearGaussianPolicy::zeroed(horizon, dx, du);
    backward_into(
        &p.dynamics,
        &p.cost,
        1e-8,
        BackwardOptions { nu: 1.0, del0: 1e-4, max_eta: 1e16 },
        &mut ws,
        &mut opt,
    )
    .unwrap();
    let r = maxent.update(&opt, &p.dynamics, &p.cost, 1.0, 10.0).unwrap();
    assert!(r.inactive && !r.converged, "{r:?}");
    assert_eq!(r.eta, 1e-8);
    assert!(r.iterations <= 12, "inactive constraint found after {} iterations", r.iterations);
    assert!(r.kl < 1e-6 * r.kl_target);
}

#[test]
fn forward_pass_propagates_the_dynamics_noise() {
    // Σ_{t+1} = F_t [Σx, Σx Kᵀ; K Σx, K Σx Kᵀ + Σu] F_tᵀ + W, written out independently.
    let (horizon, dx, du) = (6, 3, 2);
    let mut p = lq(horizon, dx, du, 92);
    let w = DMatrix::identity(dx, dx) * 0.3;
    p.dynamics = LinearGaussianDynamics::time_invariant(
        horizon,
        &p.a,
        &p.b,
        &p.c,
        &w,
        p.dynamics.x0mu.clone(),
        p.dynamics.x0sigma.clone(),
    )
    .unwrap();
    let policy = random_policy(horizon, dx, du, 0.3, 93);
    let m = forward(&policy, &p.dynamics).unwrap();
    let (mut mx, mut sx) = (p.dynamics.x0mu.clone(), p.dynamics.x0sigma.clone());
    let f = {
        let mut f = DMatrix::zeros(dx, dx + du);
        f.view_mut((0, 0), (dx, dx)).copy_from(&p.a);
        f.view_mut((0, dx), (dx, du)).copy_from(&p.b);
        f
    };
    for t in 0..horizon {
        let k = policy.gain(t);
        let mut s = DMatrix::zeros(dx + du, dx + du);
        s.view_mut((0, 0), (dx, dx)).copy_from(&sx);
        s.view_mut((0, dx), (dx, du)).copy_from(&(&sx * k.transpose()));
        s.view_mut((dx, 0), (du, dx)).copy_from(&(k * &sx));
        s.view_mut((dx, dx), (du, du)).copy_from(&(k * &sx * k.transpose() + policy.covar(t)));
        let mut mu = DVector::zeros(dx + du);
        mu.rows_mut(0, dx).copy_from(&mx);
        mu.rows_mut(dx, du).copy_from(&(k * &mx + policy.bias(t)));
        assert!((&m.sigma[t] - &s).norm() < 1e-10 * s.norm(), "Σ at t = {t}");
        assert!((&m.mu[t] - &mu).norm() < 1e-10 * (1.0 + mu.norm()), "μ at t = {t}");
        mx = &f * &mu + &p.c;
        sx = &f * &s * f.transpose() + &w;
    }
    // The η search's state-only pass: the same state blocks (and so the same KL), its action
    // blocks untouched.
    let mut state = crate::traj_opt::lqr::Marginals::zeros(horizon, dx, du);
    let mut ws = LqrWorkspace::new(horizon, dx, du);
    crate::traj_opt::lqr::forward_into(&policy, &p.dynamics, &mut ws, &mut state, crate::traj_opt::lqr::Blocks::State);
    for t in 0..horizon {
        let (a, b) = (state.sigma[t].view((0, 0), (dx, dx)), m.sigma[t].view((0, 0), (dx, dx)));
        assert!((a - b).norm() <= 1e-12 * b.norm(), "Σx at t = {t}");
        assert!(
            (state.mu[t].rows(0, dx) - m.mu[t].rows(0, dx)).norm() <= 1e-12 * (1.0 + m.mu[t].norm()),
            "μx at t = {t}"
        );
        assert_eq!(state.sigma[t].view((dx, dx), (du, du)).amax(), 0.0);
    }
    let prev = random_policy(horizon, dx, du, 0.3, 94);
    let (kl_state, kl_full) = (traj_kl(&state, &policy, &prev).unwrap(), traj_kl(&m, &policy, &prev).unwrap());
    assert!((kl_state - kl_full).abs() <= 1e-12 * kl_full.abs(), "{kl_state} vs {kl_full}");
}

#[test]
fn niw_posterior_matches_the_closed_form() {
    use crate::dynamics::{NiwPrior, gauss_fit_joint_prior};
    let mut rng = ChaCha8Rng::seed_from_u64(94);
    let (n, dxu, dy) = (7, 3, 2);
    let d = dxu + dy;
    let pts = randn(&mut rng, n, d, 1.0);
    let b = randn(&mut rng, d, d, 0.5);
    let prior = NiwPrior {
        mu0: randn(&mut rng, d, 1, 1.0).column(0).into_owned(),
        phi: &b * b.transpose() + DMatrix::identity(d, d),
        m: 2.5,
        n0: 4.0,
    };
    let reg = 1e-3;
    let (f, fc, dynsig) = gauss_fit_joint_prior(&pts, Some(&prior), dxu, reg).unwrap();
    // Σ = (N S + Φ + N m/(N+m) (μ̂−μ0)(μ̂−μ0)ᵀ)/(N + n0), S the biased empirical covariance.
    let nf = n as f64;
    let mu = pts.row_sum().transpose() / nf;
    let mut ns = DMatrix::zeros(d, d);
    for i in 0..n {
        let r = pts.row(i).transpose() - &mu;
        ns += &r * r.transpose();
    }
    let dm = &mu - &prior.mu0;
    let mut sigma = (ns + &prior.phi + (&dm * dm.transpose()) * (nf * prior.m / (nf + prior.m))) / (nf + prior.n0);
    for i in 0..dxu {
        sigma[(i, i)] += reg;
    }
    let sxx = sigma.view((0, 0), (dxu, dxu)).into_owned();
    let syx = sigma.view((dxu, 0), (dy, dxu)).into_owned();
    let want_f = &syx * sxx.clone().try_inverse().unwrap();
    let want_fc = mu.rows(dxu, dy) - &want_f * mu.rows(0, dxu);
    let want_sig = sigma.view((dxu, dxu), (dy, dy)) - &want_f * sxx * want_f.transpose();
    assert!((&f - &want_f).norm() < 1e-10 * want_f.norm());
    assert!((&fc - &want_fc).norm() < 1e-10 * (1.0 + want_fc.norm()));
    assert!((&dynsig - &want_sig).norm() < 1e-10 * want_sig.norm());
}
