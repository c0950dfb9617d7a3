#!/usr/bin/env python3
"""The policy step's routines in plain NumPy, timed on the problem `gcl bench --write-inputs DIR`
wrote, side by side with the Rust timings and results stored in the same directory.

The algorithms are GPS's (traj_opt_lqr_python: compute_costs + backward, forward, traj_distr_kl,
the bracketing eta search; dynamics_lr_prior + gauss_fit_joint_prior; prior_gmm + gmm EM), with
two departures so that both sides do the same arithmetic: the eta search has the Rust code's early
stop at the lower end of the bracket, and the GMM caches each cluster's inverse Cholesky factor
after every M-step (GPS refactors every covariance in every E-step) and whitens with a product
(GPS calls scipy's solve_triangular; this script needs NumPy only). The M-step scatter is the
centred one the Rust code uses (GPS subtracts mu mu^T from the raw second moment).

Usage: bench_gcl_numpy.py --inputs DIR [--repeats N] [--json OUT]
Threads are pinned to one (OMP/OpenBLAS/MKL/BLIS) before NumPy is imported.
"""

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
           "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

# ----------------------------------------------------------------------------- inputs

def load(d):
    with open(os.path.join(d, "header.json")) as f:
        h = json.load(f)
    arrays = {}
    for name, a in h["arrays"].items():
        arrays[name] = np.fromfile(os.path.join(d, a["file"]), dtype="<f8").reshape(a["shape"])
    return h, arrays


class Policy:
    """GPS LinearGaussianPolicy: K [T, dU, dX], k [T, dU], pol_covar, chol_pol_covar (lower here),
    inv_pol_covar [T, dU, dU]."""

    def __init__(self, K, k, covar):
        self.K, self.k, self.pol_covar = K, k, covar
        self.T, self.dU, self.dX = K.shape
        self.chol_pol_covar = np.linalg.cholesky(covar)
        self.inv_pol_covar = np.linalg.inv(covar)

    @classmethod
    def nans_like(cls, T, dU, dX):
        p = cls.__new__(cls)
        p.T, p.dU, p.dX = T, dU, dX
        p.K = np.full((T, dU, dX), np.nan)
        p.k = np.full((T, dU), np.nan)
        p.pol_covar = np.full((T, dU, dU), np.nan)
        p.chol_pol_covar = np.full((T, dU, dU), np.nan)
        p.inv_pol_covar = np.full((T, dU, dU), np.nan)
        return p


# ----------------------------------------------------------------------------- LQR (GPS)

def compute_costs(prev, Cm, cv, eta, nu):
    """GPS Algorithm.compute_costs: (C - eta log p_prev) / (eta + nu), quadratized."""
    T, dU = prev.T, prev.dU
    fCm = np.zeros(Cm.shape)
    fcv = np.zeros(cv.shape)
    eye = np.eye(dU)
    for t in range(T):
        L = prev.chol_pol_covar[t]
        inv_pol_S = np.linalg.solve(L.T, np.linalg.solve(L, eye))
        KB, kB = prev.K[t], prev.k[t]
        PKLm = np.vstack([np.hstack([KB.T.dot(inv_pol_S).dot(KB), -KB.T.dot(inv_pol_S)]),
                          np.hstack([-inv_pol_S.dot(KB), inv_pol_S])])
        PKLv = np.concatenate([KB.T.dot(inv_pol_S).dot(kB), -inv_pol_S.dot(kB)])
        fCm[t] = (Cm[t] + PKLm * eta) / (eta + nu)
        fcv[t] = (cv[t] + PKLv * eta) / (eta + nu)
    return fCm, fcv


def backward(prev, dyn, cost, eta, nu, del0, max_eta):
    """GPS TrajOptLQRPython.backward; returns (policy, eta)."""
    T, dU, dX = prev.T, prev.dU, prev.dX
    Fm, fv = dyn["fm"], dyn["fv"]
    ix, iu = slice(dX), slice(dX, dX + dU)
    eta0, del_ = eta, del0
    eye = np.eye(dU)
    while True:
        traj = Policy.nans_like(T, dU, dX)
        Vxx = np.zeros((T, dX, dX))
        Vx = np.zeros((T, dX))
        Qtt = np.zeros((T, dX + dU, dX + dU))
        Qt = np.zeros((T, dX + dU))
        fCm, fcv = compute_costs(prev, cost["cm"], cost["cv"], eta, nu)
        fail = None
        for t in range(T - 1, -1, -1):
            Qtt[t] = fCm[t]
            Qt[t] = fcv[t]
            if t < T - 1:
                Qtt[t] += Fm[t].T.dot(Vxx[t + 1]).dot(Fm[t])
                Qt[t] += Fm[t].T.dot(Vx[t + 1] + Vxx[t + 1].dot(fv[t]))
            Qtt[t] = 0.5 * (Qtt[t] + Qtt[t].T)
            inv_term = Qtt[t, iu, iu]
            k_term = Qt[t, iu]
            K_term = Qtt[t, iu, ix]
            try:
                L = np.linalg.cholesky(inv_term)
            except np.linalg.LinAlgError:
                fail = t
                break
            traj.inv_pol_covar[t] = inv_term
            traj.pol_covar[t] = np.linalg.solve(L.T, np.linalg.solve(L, eye))
            traj.chol_pol_covar[t] = np.linalg.cholesky(traj.pol_covar[t])
            traj.k[t] = -np.linalg.solve(L.T, np.linalg.solve(L, k_term))
            traj.K[t] = -np.linalg.solve(L.T, np.linalg.solve(L, K_term))
            Vxx[t] = Qtt[t, ix, ix] + Qtt[t, ix, iu].dot(traj.K[t])
            Vx[t] = Qt[t, ix] + Qtt[t, ix, iu].dot(traj.k[t])
            Vxx[t] = 0.5 * (Vxx[t] + Vxx[t].T)
        if fail is None:
            return traj, eta
        eta = eta0 + del_
        del_ *= 2
        if eta >= max_eta:
            raise ValueError("Failed to find PD solution even for very large eta")


def forward(traj, dyn):
    """GPS TrajOptLQRPython.forward: state-action marginals mu [T, dX+dU], sigma [T, dX+dU, dX+dU]."""
    T, dU, dX = traj.T, traj.dU, traj.dX
    ix = slice(dX)
    Fm, fv, dyn_covar = dyn["fm"], dyn["fv"], dyn["dyn_covar"]
    sigma = np.zeros((T, dX + dU, dX + dU))
    mu = np.zeros((T, dX + dU))
    sigma[0, ix, ix] = dyn["x0sigma"]
    mu[0, ix] = dyn["x0mu"]
    for t in range(T):
        K = traj.K[t]
        sigma[t] = np.vstack([
            np.hstack([sigma[t, ix, ix], sigma[t, ix, ix].dot(K.T)]),
            np.hstack([K.dot(sigma[t, ix, ix]), K.dot(sigma[t, ix, ix]).dot(K.T) + traj.pol_covar[t]]),
        ])
        mu[t] = np.hstack([mu[t, ix], K.dot(mu[t, ix]) + traj.k[t]])
        if t < T - 1:
            sigma[t + 1, ix, ix] = Fm[t].dot(sigma[t]).dot(Fm[t].T) + dyn_covar[t]
            mu[t + 1, ix] = Fm[t].dot(mu[t]) + fv[t]
    return mu, sigma


def traj_distr_kl(mu, sigma, new, prev):
    """GPS traj_distr_kl: sum over t of E_new[log p_new(u|x) - log p_prev(u|x)], clamped at 0."""
    T, dU = mu.shape[0], new.dU
    eye = np.eye(dU)
    kl = np.zeros(T)
    for t in range(T):
        mu_t, sigma_t = mu[t], sigma[t]
        Kp, Kn, kp, kn = prev.K[t], new.K[t], prev.k[t], new.k[t]
        Lp, Ln = prev.chol_pol_covar[t], new.chol_pol_covar[t]
        logdet_prev = 2 * np.sum(np.log(np.diag(Lp)))
        logdet_new = 2 * np.sum(np.log(np.diag(Ln)))
        prc_prev = np.linalg.solve(Lp.T, np.linalg.solve(Lp, eye))
        prc_new = np.linalg.solve(Ln.T, np.linalg.solve(Ln, eye))
        M_prev = np.r_[np.c_[Kp.T.dot(prc_prev).dot(Kp), -Kp.T.dot(prc_prev)], np.c_[-prc_prev.dot(Kp), prc_prev]]
        M_new = np.r_[np.c_[Kn.T.dot(prc_new).dot(Kn), -Kn.T.dot(prc_new)], np.c_[-prc_new.dot(Kn), prc_new]]
        v_prev = np.r_[Kp.T.dot(prc_prev).dot(kp), -prc_prev.dot(kp)]
        v_new = np.r_[Kn.T.dot(prc_new).dot(kn), -prc_new.dot(kn)]
        c_prev = 0.5 * kp.T.dot(prc_prev).dot(kp)
        c_new = 0.5 * kn.T.dot(prc_new).dot(kn)
        dM = M_new - M_prev
        kl[t] = max(0.0, -0.5 * mu_t.T.dot(dM).dot(mu_t) - mu_t.T.dot(v_new - v_prev) - c_new + c_prev
                    - 0.5 * np.sum(sigma_t * dM) - 0.5 * logdet_new + 0.5 * logdet_prev)
    return np.sum(kl)


def update(prev, dyn, cost, eta, step_mult, sc):
    """GPS TrajOptLQRPython.update (bracketing in log space), as TrajOptLqr::update runs it."""
    T = prev.T
    kl_target = sc["kl_step"] * step_mult * T
    min_eta, max_eta = sc["min_eta"], sc["max_eta"]
    eta = min(max(eta, sc["min_eta"]), sc["max_eta"])
    for itr in range(int(sc["max_iterations"])):
        traj, eta = backward(prev, dyn, cost, eta, sc["nu"], sc["del0"], sc["max_eta"])
        mu, sigma = forward(traj, dyn)
        kl = traj_distr_kl(mu, sigma, traj, prev)
        con = kl - kl_target
        if abs(con) < 0.1 * kl_target:
            return traj, eta, kl, itr + 1
        if con < 0:
            if eta <= sc["min_eta"] * (1 + 1e-9):
                return traj, eta, kl, itr + 1
            max_eta = eta
            eta = max(np.sqrt(min_eta * max_eta), 0.1 * max_eta)
        else:
            min_eta = eta
            eta = min(np.sqrt(min_eta * max_eta), 10.0 * min_eta)
    return traj, eta, kl, int(sc["max_iterations"])


# ----------------------------------------------------------------------------- GMM (GPS gmm.py)

def logsum(vec, axis=0, keepdims=True):
    maxv = np.max(vec, axis=axis, keepdims=keepdims)
    maxv[maxv == -float("inf")] = 0
    with np.errstate(divide="ignore"):  # a cluster with no mass left: log 0 = -inf, as in GPS
        return np.log(np.sum(np.exp(vec - maxv), axis=axis, keepdims=keepdims)) + maxv


class GMM:
    def __init__(self, mu, sigma, logmass, n_fit):
        self.mu, self.sigma = mu.copy(), sigma.copy()
        self.logmass = logmass.reshape(-1, 1).copy()
        self.N = n_fit
        self.factor()

    def factor(self):
        """Inverse Cholesky factors and half log-determinants of every covariance."""
        L = np.linalg.cholesky(self.sigma)
        self.linv = np.linalg.inv(L)
        self.half_logdet = np.sum(np.log(np.diagonal(L, axis1=1, axis2=2)), axis=1)

    def estep(self, data):
        """logobs [N, K] = log pi_k + log N(x_i; mu_k, Sigma_k)."""
        N, D = data.shape
        K = self.sigma.shape[0]
        logobs = -0.5 * np.ones((N, K)) * D * np.log(2 * np.pi)
        for i in range(K):
            logobs[:, i] -= self.half_logdet[i]
            soln = (data - self.mu[i]).dot(self.linv[i].T)
            logobs[:, i] -= 0.5 * np.sum(soln ** 2, axis=1)
        logobs += self.logmass.T
        return logobs

    def estep_small(self, pts):
        """estep for a handful of points, all clusters in one batched product."""
        D = pts.shape[1]
        diff = pts[None, :, :] - self.mu[:, None, :]                  # [K, n, D]
        soln = np.matmul(diff, np.transpose(self.linv, (0, 2, 1)))    # [K, n, D]
        logobs = (-0.5 * D * np.log(2 * np.pi) - self.half_logdet[:, None]
                  - 0.5 * np.sum(soln ** 2, axis=2) + self.logmass)  # [K, n]
        return logobs.T

    def update(self, data, K, max_iterations, tol, reg):
        """EM warm-started from the current parameters; returns the log-likelihoods."""
        N, D = data.shape
        lls = []
        prevll = -float("inf")
        for _ in range(max_iterations):
            logobs = self.estep(data)
            ll = np.sum(logsum(logobs, axis=1))
            lls.append(ll)
            # gcl's rule (GmmConfig::rel_tol): GPS's relative change, safe for a negative ll.
            if ll - prevll < tol * abs(prevll):
                break
            prevll = ll
            logw = logobs - logsum(logobs, axis=1)
            logwn = logw - logsum(logw, axis=0)
            w = np.exp(logwn)
            self.logmass = logsum(logw, axis=0).T
            self.logmass = self.logmass - logsum(self.logmass, axis=0)
            mass = np.exp(self.logmass)
            w[:, (mass < (1.0 / K) * 1e-4)[:, 0]] = 1.0 / N
            self.mu = w.T.dot(data)
            for i in range(K):
                wd = (data - self.mu[i]) * np.sqrt(w[:, i:i + 1])
                s = wd.T.dot(wd)
                self.sigma[i] = 0.5 * (s + s.T) + reg * np.eye(D)
            self.factor()
        self.N = N
        return lls

    def inference(self, pts):
        """GPS GMM.inference: mu0, Phi, m, n0 for the points (clusterwts + moments)."""
        logwts = self.estep_small(pts)
        logwts = logwts - logsum(logwts, axis=1)
        logwts = logsum(logwts, axis=0) - np.log(pts.shape[0])
        wts = np.exp(logwts.T)                                   # [K, 1]
        mu = np.sum(self.mu * wts, axis=0)
        diff = self.mu - mu
        phi = np.sum((self.sigma + diff[:, :, None] * diff[:, None, :]) * wts[:, :, None], axis=0)
        n0 = (self.N - 2 - mu.shape[0]) / self.N
        return mu, phi, 1.0, n0


def prior_data(states, actions):
    """Rows [x_t, u_t, x_{t+1}] of every trajectory, trajectory by trajectory."""
    return np.concatenate([states[:, :-1, :], actions, states[:, 1:, :]], axis=2).reshape(-1, 2 * states.shape[2]
                                                                                         + actions.shape[2])


def prior_update(gmm, buf_x, buf_u, new_x, new_u, sc):
    """GPS DynamicsPriorGMM.update: keep the newest max_samples trajectories, refit warm-started."""
    x = np.concatenate([buf_x, new_x])[-int(sc["prior_max_samples"]):]
    u = np.concatenate([buf_u, new_u])[-int(sc["prior_max_samples"]):]
    data = prior_data(x, u)
    K = int(max(2, min(sc["prior_max_clusters"], data.shape[0] // sc["prior_min_samples_per_cluster"])))
    return gmm.update(data, K, int(sc["gmm_max_iterations"]), sc["gmm_rel_tol"], sc["gmm_reg"])


# ----------------------------------------------------------------------------- dynamics fit (GPS)

def gauss_fit_joint_prior(pts, mu0, Phi, m, n0, dwts, dX, dU, sig_reg):
    mun = np.sum((pts.T * dwts).T, axis=0)
    diff = pts - mun
    empsig = diff.T.dot(diff * dwts[:, None])
    empsig = 0.5 * (empsig + empsig.T)
    N = dwts.shape[0]
    mu = mun
    sigma = (N * empsig + Phi + (N * m) / (N + m) * np.outer(mun - mu0, mun - mu0)) / (N + n0)
    sigma = 0.5 * (sigma + sigma.T)
    sigma += sig_reg
    fd = np.linalg.solve(sigma[:dX, :dX], sigma[:dX, dX:dX + dU]).T
    fc = mu[dX:dX + dU] - fd.dot(mu[:dX])
    dynsig = sigma[dX:dX + dU, dX:dX + dU] - fd.dot(sigma[:dX, :dX]).dot(fd.T)
    dynsig = 0.5 * (dynsig + dynsig.T)
    return fd, fc, dynsig


def fit_dynamics(X, U, gmm, sc):
    """GPS DynamicsLRPrior.fit over all T transitions (X [N, T+1, dX]) and the initial state."""
    N, T, dU = U.shape
    dX = X.shape[2]
    Fm = np.zeros((T, dX, dX + dU))
    fv = np.zeros((T, dX))
    dyn_covar = np.zeros((T, dX, dX))
    it = slice(dX + dU)
    sig_reg = np.zeros((2 * dX + dU, 2 * dX + dU))
    sig_reg[it, it] = sc["regularization"] * np.eye(dX + dU)
    dwts = (1.0 / N) * np.ones(N)
    strength = sc["prior_strength"]
    for t in range(T):
        Ys = np.c_[X[:, t, :], U[:, t, :], X[:, t + 1, :]]
        mu0, Phi, mm, n0 = gmm.inference(Ys)
        n0, mm = n0 * strength, mm * strength
        Phi = Phi * mm
        Fm[t], fv[t], dyn_covar[t] = gauss_fit_joint_prior(Ys, mu0, Phi, mm, n0, dwts, dX + dU, dX, sig_reg)
    # Initial state as the Rust code does it: diagonal empirical variance, NIW posterior with the
    # prior's x0 (mean and diagonal variance of the buffer's x0, m = n0 = dX * strength).
    x0 = X[:, 0, :]
    x0mu = x0.mean(axis=0)
    x0sigma = np.diag(np.maximum(x0.var(axis=0), sc["initial_state_var"]))
    bx0 = gmm.buffer_x0
    pmu = bx0.mean(axis=0)
    pm = dX * strength
    phi = np.diag(pm * ((bx0 - pmu) ** 2).mean(axis=0))
    dm = x0mu - pmu
    x0sigma = (N * x0sigma + phi + N * pm / (N + pm) * np.outer(dm, dm)) / (N + pm)
    return Fm, fv, dyn_covar, x0mu, x0sigma


# ----------------------------------------------------------------------------- timing and checks

def timeit(repeats, f):
    f()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        ts.append((time.perf_counter() - t0) * 1e3)
    ts.sort()
    return ts[len(ts) // 2], ts[0]


def rel(a, b):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-300))


def gemm_rate():
    n = 256
    a = np.sin(np.arange(n * n, dtype=float) * 0.001).reshape(n, n)
    b = a.T.copy()
    med, _ = timeit(10, lambda: a.dot(b))
    return 2.0 * n ** 3 / (med * 1e-3) / 1e9


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--inputs", required=True, help="directory written by gcl bench --write-inputs")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--json", help="also write the NumPy timings and checks to this file")
    args = ap.parse_args()
    h, A = load(args.inputs)
    sc, res = h["scalars"], h["results"]
    rust = {r["name"]: r for r in res["report"]["routines"]}
    dyn = {k: A[k] for k in ("fm", "fv", "dyn_covar", "x0mu", "x0sigma")}
    cost = {"cm": A["cm"], "cv": A["cv"]}
    prev = Policy(A["prev_gain"], A["prev_bias"], A["prev_covar"])
    reps = args.repeats
    slow = max(3, (reps + 3) // 4)
    rows, checks = {}, []

    def check(name, value, tol):
        checks.append((name, value, tol, value <= tol))

    eta_star = res["eta"]
    rows["backward"] = timeit(reps, lambda: backward(prev, dyn, cost, eta_star, sc["nu"], sc["del0"], sc["max_eta"]))
    pol, _ = backward(prev, dyn, cost, eta_star, sc["nu"], sc["del0"], sc["max_eta"])
    check("backward K_t vs Rust (rel. Frobenius, all t)", rel(pol.K, A["out_backward_gain"]), 1e-8)
    check("backward k_t vs Rust", rel(pol.k, A["out_backward_bias"]), 1e-8)
    check("backward Σ_t vs Rust", rel(pol.pol_covar, A["out_backward_covar"]), 1e-8)
    rows["forward"] = timeit(reps, lambda: forward(pol, dyn))
    mu, sigma = forward(pol, dyn)
    check("forward Σ_t vs Rust", rel(sigma, A["out_forward_sigma"]), 1e-8)
    check("forward μ_t vs Rust", rel(mu, A["out_forward_mu"]), 1e-8)
    rows["kl"] = timeit(reps, lambda: traj_distr_kl(mu, sigma, pol, prev))
    kl = traj_distr_kl(mu, sigma, pol, prev)
    check("KL vs Rust (relative)", abs(kl - res["backward_kl"]) / abs(res["backward_kl"]), 1e-8)
    rows["update"] = timeit(reps, lambda: update(prev, dyn, cost, sc["eta0"], sc["step_mult"], sc))
    upol, ueta, ukl, uit = update(prev, dyn, cost, sc["eta0"], sc["step_mult"], sc)
    check(f"η search: iterations {uit} vs Rust {res['iterations']} (difference)", abs(uit - res["iterations"]), 0)
    check(f"η search: η = {ueta:.6e} vs Rust {res['eta']:.6e} (relative)", abs(ueta - res["eta"]) / res["eta"], 1e-12)
    check(f"η search: KL = {ukl:.6f} vs Rust {res['kl']:.6f} (relative)", abs(ukl - res["kl"]) / res["kl"], 1e-8)
    check("η search K_t vs Rust", rel(upol.K, A["out_update_gain"]), 1e-8)

    def before():
        return GMM(A["prior_before_mu"], A["prior_before_sigma"], A["prior_before_logmass"], int(sc["prior_n_fit"]))

    K = int(res["clusters"])
    buf_x = np.concatenate([A["buffer_states"], A["samples_states"]])[-int(sc["prior_max_samples"]):]
    buf_u = np.concatenate([A["buffer_actions"], A["samples_actions"]])[-int(sc["prior_max_samples"]):]
    data = prior_data(buf_x, buf_u)
    em_it = int(res["em_iterations"])
    g = before()
    t = timeit(slow, lambda: before().update(data, K, em_it, -1.0, sc["gmm_reg"]))
    rows["em_iteration"] = (t[0] / em_it, t[1] / em_it)
    lls = g.update(data, K, em_it, -1.0, sc["gmm_reg"])
    check("EM log-likelihoods vs Rust (relative, all iterations)", rel(lls, res["em_ll"]), 1e-8)
    check("EM means vs Rust", rel(g.mu, A["out_em_mu"]), 1e-6)

    rows["prior_update"] = timeit(slow, lambda: prior_update(before(), A["buffer_states"], A["buffer_actions"],
                                                              A["samples_states"], A["samples_actions"], sc))
    g = before()
    plls = prior_update(g, A["buffer_states"], A["buffer_actions"], A["samples_states"], A["samples_actions"], sc)
    check(f"prior update: EM iterations {len(plls)} vs Rust {res['prior_iterations']} (difference)",
          abs(len(plls) - res["prior_iterations"]), 0)
    check("prior update: final log-likelihood vs Rust (relative)",
          abs(plls[-1] - res["prior_ll"][-1]) / abs(res["prior_ll"][-1]), 1e-8)

    after = GMM(A["prior_after_mu"], A["prior_after_sigma"], A["prior_after_logmass"], data.shape[0])
    after.buffer_x0 = buf_x[:, 0, :]
    X, U = A["samples_states"], A["samples_actions"]
    rows["fit_dynamics"] = timeit(reps, lambda: fit_dynamics(X, U, after, sc))
    Fm, fv, dc, x0mu, x0sigma = fit_dynamics(X, U, after, sc)
    check("fit F_t vs Rust", rel(Fm, A["out_fit_fm"]), 1e-8)
    check("fit f_t vs Rust", rel(fv, A["out_fit_fv"]), 1e-8)
    check("fit Σ^dyn_t vs Rust", rel(dc, A["out_fit_dyn_covar"]), 1e-8)
    check("fit x0 Σ vs Rust", rel(x0sigma, A["out_fit_x0sigma"]), 1e-10)

    m = res["report"]["machine"]
    np_gemm = gemm_rate()
    order = ["backward", "forward", "kl", "update", "prior_update", "em_iteration", "fit_dynamics"]
    print(f"NumPy {np.__version__}, 1 thread (OMP/OPENBLAS/MKL_NUM_THREADS=1); Rust 1 thread")
    print(f"core: {m['cpu_model']}, {m['isa']}, nominal {m['ghz']:.2f} GHz → peak {m['peak_gflops']:.1f} GFLOP/s "
          f"({m['flop_per_cycle']:.0f} FLOP/cycle); GEMM 256³: Rust {m['gemm_gflops']:.1f}, "
          f"NumPy {np_gemm:.1f} GFLOP/s")
    print(f"η search: Rust {res['iterations']} iterations, NumPy {uit}; prior update: Rust {res['prior_iterations']} "
          f"EM iterations, NumPy {len(plls)}; GMM {data.shape[0]} points × {data.shape[1]}, K = {K}")
    print()
    print("| routine | Rust ms | NumPy ms | NumPy / Rust | ≥ 20×? | Rust GFLOP/s | % of peak |")
    print("|---|---:|---:|---:|:---:|---:|---:|")
    out = {"numpy": np.__version__, "numpy_gemm_gflops": np_gemm, "routines": [], "checks": []}
    for name in order:
        r = rust[name]
        n_med, n_min = rows[name]
        ratio = n_med / r["median_ms"]
        label = name + (f" ({r['iterations']} it.)" if r.get("iterations") and name != "em_iteration" else "")
        print(f"| {label} | {r['median_ms']:.3f} | {n_med:.2f} | {ratio:.1f}× | {'yes' if ratio >= 20 else 'no'} "
              f"| {r['gflops']:.2f} | {100 * r['gflops'] / m['peak_gflops']:.1f}% |")
        out["routines"].append({"name": name, "rust_ms": r["median_ms"], "numpy_ms": n_med, "numpy_min_ms": n_min,
                                "ratio": ratio, "rust_gflops": r["gflops"]})
    print()
    print("Same results (NumPy vs Rust on identical inputs):")
    ok = True
    for name, v, tol, good in checks:
        ok &= good
        print(f"  {'ok  ' if good else 'FAIL'} {name}: {v:.2e} (≤ {tol:g})")
        out["checks"].append({"check": name, "value": v, "tol": tol, "ok": bool(good)})
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
