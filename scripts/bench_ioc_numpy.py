#!/usr/bin/env python3
"""The guided-cost-learning IOC loss and its gradient in plain NumPy (float64), the peer of the
Rust benchmark: it reads a problem `gcl bench-train --write-inputs DIR` wrote (DIR/nav2d or
DIR/peg), checks its loss and gradient against the Rust answers stored there, and times one loss+gradient evaluation.

The cost is c_t = ||A y(x_t) + b||^2, y a ReLU MLP with a linear features layer; the loss is
mean demo cost + (logsumexp(-C - log q) - log B) + lcr_weight*lcr + mono_weight*mono. The gradient
is hand-written backpropagation, batched over all B*T states at once with matrix products.

Usage: bench_ioc_numpy.py DIR [--repeats N] [--json]   (scripts/bench.sh gcl-ioc calls it)
Exit code 1 when the loss (relative error > 1e-8) or the gradient (> 1e-6) disagrees with Rust.
Threads are pinned to one (OMP/OpenBLAS/MKL/BLIS) before NumPy is imported, as bench_gcl_numpy.py does.
"""

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
           "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

try:
    import numpy as np  # noqa: E402
except ImportError:  # scripts/bench.sh falls back to .venv or a /tmp venv that has NumPy
    sys.exit("bench_ioc_numpy.py needs NumPy; run it with a Python that has it (e.g. .venv/bin/python)")

LOSS_TOL, GRAD_TOL = 1e-8, 1e-6
PARTS = ("demo_cost", "log_partition", "lcr", "mono")


def load(d):
    with open(os.path.join(d, "header.json")) as f:
        h = json.load(f)
    arrays = {name: np.fromfile(os.path.join(d, a["file"]), dtype="<f8").reshape(a["shape"])
              for name, a in h["arrays"].items()}
    return h, arrays


def blocks(h):
    """(name, shape) of each block of theta, in its flat layout; checks the header is consistent."""
    layers, out = [tuple(layer) for layer in h["layers"]], []
    prev = h["dx"]
    for i, (o, n) in enumerate(layers, 1):
        if n != prev:
            sys.exit(f"header: layer {i} takes {n} inputs, previous gives {prev}")
        out += [(f"W{i}", (o, n)), (f"b{i}", (o,))]
        prev = o
    if prev != h["features"]:
        sys.exit(f"header: last layer gives {prev}, features is {h['features']}")
    return out + [("A", (prev, prev)), ("b", (prev,))]


def unpack(theta, spec):
    # Views into theta, so unpacking costs nothing inside the timed call.
    views, k = [], 0
    for _, shape in spec:
        n = int(np.prod(shape))
        views.append(theta[k:k + n].reshape(shape))
        k += n
    if k != theta.size:
        sys.exit(f"theta has {theta.size} entries, layers need {k}")
    return views


def loss_and_grad(theta, spec, X, B, T, action_cost, log_q, nd, lcr_w, mono_w, margin):
    """X: [B*T, dx] states. Returns (loss, parts dict, flat gradient in theta's layout)."""
    p = unpack(theta, spec)
    Ws, bs, A, b = p[0:-2:2], p[1:-2:2], p[-2], p[-1]
    L = len(Ws)
    # Forward; keep each layer's input (for dW) and pre-activation (for the ReLU mask).
    inputs, pre = [X], []
    h = X
    for k in range(L):
        a = h @ Ws[k].T
        a += bs[k]
        if k < L - 1:
            pre.append(a)
            h = np.maximum(a, 0.0)
            inputs.append(h)
        else:
            h = a  # features layer: linear
    y = h
    r = y @ A.T
    r += b
    c = np.einsum("ij,ij->i", r, r).reshape(B, T)

    C = c.sum(axis=1) + action_cost
    demo_cost = C[:nd].mean()
    z = -C - log_q
    m = z.max()
    e = np.exp(z - m)  # shifted by the max so logsumexp cannot overflow
    s = e.sum()
    log_partition = m + np.log(s) - np.log(B)
    d2 = c[:, 2:] - 2.0 * c[:, 1:-1] + c[:, :-2]
    lcr = np.sum(d2 * d2) / B
    hinge = np.maximum(c[:nd, 1:] - c[:nd, :-1] + margin, 0.0)
    mono = np.sum(hinge * hinge) / nd
    loss = demo_cost + log_partition + lcr_w * lcr + mono_w * mono

    # dloss/dc_t for every (trajectory, t); C is a plain sum over t, so its terms broadcast.
    g = np.empty((B, T))
    g[:] = (-e / s)[:, None]  # log-partition: -softmax(z) on every row, demos included
    g[:nd] += 1.0 / nd  # demo cost
    q = (2.0 * lcr_w / B) * d2  # lcr: each second difference touches c_{t-1}, c_t, c_{t+1}
    g[:, 2:] += q
    g[:, 1:-1] -= 2.0 * q
    g[:, :-2] += q
    q = (2.0 * mono_w / nd) * hinge  # mono: zero where the hinge is inactive
    g[:nd, 1:] += q
    g[:nd, :-1] -= q

    # Backward through c = ||r||^2, r = A y + b, then the layers, all rows at once.
    dr = r * (2.0 * g.reshape(-1, 1))
    grads = [None] * len(spec)
    grads[-2], grads[-1] = dr.T @ y, dr.sum(axis=0)
    dh = dr @ A
    for k in range(L - 1, -1, -1):
        if k < L - 1:
            dh *= pre[k] > 0.0  # relu'(0) = 0
        grads[2 * k], grads[2 * k + 1] = dh.T @ inputs[k], dh.sum(axis=0)
        if k > 0:
            dh = dh @ Ws[k]
    grad = np.concatenate([gr.ravel() for gr in grads])
    return loss, dict(demo_cost=demo_cost, log_partition=log_partition, lcr=lcr, mono=mono), grad


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", help="DIR/nav2d or DIR/peg written by gcl bench-train --write-inputs DIR")
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--json", action="store_true", help="end with one JSON line of the results")
    args = ap.parse_args()

    h, arr = load(args.dir)
    spec = blocks(h)
    nd, B, T, dx = h["n_demos"], h["n_demos"] + h["n_samples"], h["horizon"], h["dx"]
    states = arr["states"]
    if states.shape != (B, T, dx):
        sys.exit(f"states has shape {states.shape}, header says {(B, T, dx)}")
    X = np.ascontiguousarray(states.reshape(B * T, dx))
    theta = arr["theta"].reshape(-1)
    def call():
        return loss_and_grad(theta, spec, X, B, T, arr["action_cost"].reshape(-1), arr["log_q"].reshape(-1), nd,
                             h["lcr_weight"], h["mono_weight"], h["mono_margin"])

    loss, parts, grad = call()
    res = h.get("results", {})
    print(f"IOC loss+grad: B={B} ({nd} demos) T={T} dx={dx} layers={h['layers']} "
          f"F={h['features']} theta={theta.size}")
    # The loss error is the worst over the loss and whichever of its parts Rust reported.
    loss_error = 0.0
    for name, val in [("loss", loss)] + [(k, parts[k]) for k in PARTS]:
        if name in res:
            err = abs(val - res[name]) / (1.0 + abs(val))
            loss_error = max(loss_error, err)
            print(f"  {name:14s} numpy {val:+.15e}  rust {res[name]:+.15e}  rel err {err:.2e}")
    if "loss" not in res:
        loss_error = float("inf")
        print("  results.loss missing from header")
    ref = arr["out_grad"].reshape(-1)
    diff = np.abs(grad - ref)
    grad_error = float(diff.max() / max(1.0, np.abs(ref).max()))
    i = int(diff.argmax())
    edges = np.cumsum([int(np.prod(s)) for _, s in spec])
    where = spec[int(np.searchsorted(edges, i, side="right"))][0]  # block of the worst entry
    print(f"  gradient       max|grad| {np.abs(ref).max():.3e}  rel err {grad_error:.2e} "
          f"(worst at theta[{i}], block {where})")
    ok = loss_error <= LOSS_TOL and grad_error <= GRAD_TOL
    print(f"  check {'ok' if ok else 'FAIL'} (tolerances loss {LOSS_TOL:g}, grad {GRAD_TOL:g})")

    for _ in range(20):  # warm-ups: caches, allocator, BLAS setup
        call()
    times = []
    for _ in range(max(1, args.repeats)):
        t0 = time.perf_counter()
        call()
        times.append(time.perf_counter() - t0)
    med, mn = float(np.median(times)), float(np.min(times))
    rust = h.get("rust") or {}
    rust_med = rust.get("step_seconds_median")
    ratio = med / rust_med if rust_med else None
    print(f"  numpy  median {med * 1e3:.4f} ms  min {mn * 1e3:.4f} ms  ({len(times)} runs)")
    if rust_med:
        rmin = rust.get("step_seconds_min")
        extra = f"  min {rmin * 1e3:.4f} ms" if rmin else ""
        print(f"  rust   median {rust_med * 1e3:.4f} ms{extra}  numpy/rust {ratio:.2f}")
    if args.json:
        print(json.dumps(dict(loss_error=loss_error, grad_error=grad_error, median_s=med, min_s=mn,
                              rust_median_s=rust_med, ratio_numpy_over_rust=ratio)))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
