"""Benchmark: Algorithm-2 lane changes planned per second and curvature samples evaluated per second.

"Planned" = for every path of the batch, from (W, κ̄_max, side, start pose) compute K, L, d, ℓ, θ and the
global control points of all four quartic pieces (4×5×2 numbers): everything a table or a controller needs.
"Curvature samples" = signed curvature of those pieces at m parameter values per piece (4·m per path).
Compared in the same run with a vectorised NumPy implementation written here, and the `bezier` package
(curvature only, one curve at a time; it has no batch API) when it is importable.

    .venv/bin/python experiments/bench/paths.py [--quick] [--json] [--n 100000] [--m 64]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np


def numpy_plan(W, kb, side, start):
    """Vectorised NumPy Algorithm 2 (corrected), (docs/model.md §4) -> (B, 4, 5, 2) global control points."""
    a = 256.0 / (W * kb) ** 2
    K = np.sqrt(0.5 * a / (np.sqrt(1.0 + a) + 1.0))
    s = np.sqrt(1.0 + K * K)
    d = s * W / (3.0 * K)
    ell = 1.5 * K * d
    theta = np.arctan(K)
    sp = -np.sign(side)
    B = W.shape[0]
    z = np.zeros(B)
    base = np.stack([np.stack([z, z], -1), np.stack([z, ell / 4], -1), np.stack([sp * d / 2, ell / 2], -1),
                     np.stack([sp * d, 3 * ell / 4], -1), np.stack([sp * d, ell], -1)], 1)  # (B, 5, 2)
    # de Casteljau halves at t = 1/2
    pts, left, right = base, [base[:, 0]], [base[:, 4]]
    while pts.shape[1] > 1:
        pts = 0.5 * (pts[:, :-1] + pts[:, 1:])
        left.append(pts[:, 0])
        right.append(pts[:, -1])
    h1, h2 = np.stack(left, 1), np.stack(right[::-1], 1)
    refl = np.array([1.0, -1.0])
    pa = h1[:, ::-1] * refl
    pd = h2[:, ::-1] * refl + np.stack([z, 2 * ell], -1)[:, None]
    zeta = np.stack([pa, h1, h2, pd], 1) + np.stack([-sp * d / 2, ell / 2], -1)[:, None, None]
    ang = (-sp * (np.pi / 2 - theta))[:, None, None]
    c, sn = np.cos(ang), np.sin(ang)
    rx, ry = c * zeta[..., 0] - sn * zeta[..., 1], sn * zeta[..., 0] + c * zeta[..., 1]
    u, v = ry, -rx
    c0, s0 = np.cos(start[:, 2])[:, None, None], np.sin(start[:, 2])[:, None, None]
    X = start[:, 0, None, None] + c0 * u - s0 * v
    Y = start[:, 1, None, None] + s0 * u + c0 * v
    return np.stack([X, Y], -1)


def numpy_curvature(pieces, t):
    """Signed curvature of quartic pieces (..., 5, 2) at parameters t (m,): Bernstein derivatives in NumPy."""
    d1c = 4 * np.diff(pieces, axis=-2)
    d2c = 3 * np.diff(d1c, axis=-2)
    b3 = np.stack([(1 - t) ** 3, 3 * t * (1 - t) ** 2, 3 * t**2 * (1 - t), t**3], -1)  # (m, 4)
    b2 = np.stack([(1 - t) ** 2, 2 * t * (1 - t), t**2], -1)
    d1 = np.einsum("mk,...kd->...md", b3, d1c)
    d2 = np.einsum("mk,...kd->...md", b2, d2c)
    cr = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]
    return cr / np.hypot(d1[..., 0], d1[..., 1]) ** 3


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (smoke test)")
    ap.add_argument("--json", action="store_true", help="end with one JSON line")
    ap.add_argument("--n", type=int, default=None, help="paths per batch (default 100000, quick 2000)")
    ap.add_argument("--m", type=int, default=None, help="curvature samples per piece (default 64, quick 16)")
    args = ap.parse_args(argv)
    n = args.n or (2000 if args.quick else 100_000)
    m = args.m or (16 if args.quick else 64)
    repeats = 2 if args.quick else 5

    import jax
    import jax.numpy as jnp
    from harness import emit, result, time_call
    from jaxdrive.kernels import bezier as bz
    from jaxdrive.kernels import curves

    rng = np.random.default_rng(0)
    W = rng.uniform(3.0, 4.5, n)
    kb = rng.uniform(0.01, 0.3, n)
    side = rng.choice([-1.0, 1.0], n)
    start = np.stack([rng.uniform(-100, 100, n), rng.uniform(-100, 100, n), rng.uniform(-np.pi, np.pi, n)], -1)
    Wj, kj, sj, stj = (jnp.asarray(a, jnp.float32) for a in (W, kb, side, start))

    plan_jax = jax.jit(jax.vmap(lambda w, k, s, x: bz.algorithm2(w, k, s, x).pieces))
    t = np.linspace(0.0, 1.0, m)
    tj = jnp.asarray(t, jnp.float32)
    curv_one = lambda c: jax.vmap(lambda cc: curves.bezier_curvature(cc, tj))(c)  # (4, m)
    curv_jax = jax.jit(jax.vmap(curv_one))

    # compile (user time, its own column), then correctness in the same run: the two implementations agree
    t0 = time.perf_counter()
    jax.block_until_ready(plan_jax(Wj, kj, sj, stj))
    cp_j = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(curv_jax(jnp.asarray(numpy_plan(W[:n], kb, side, start), jnp.float32)))
    cc_j = time.perf_counter() - t0
    pj = np.asarray(plan_jax(Wj, kj, sj, stj))
    pn = numpy_plan(W, kb, side, start)
    err = float(np.max(np.abs(pj - pn)))
    kj_ = np.asarray(curv_jax(jnp.asarray(pn, jnp.float32)))
    kn = numpy_curvature(pn, t)
    kerr = float(np.max(np.abs(kj_ - kn)) / np.max(np.abs(kn)))
    kmax_err = float(np.max(np.abs(np.max(np.abs(kn), axis=(1, 2)) / kb - 1)))

    results = []
    tp_j = time_call(plan_jax, Wj, kj, sj, stj, repeats=repeats)
    tp_n = time_call(lambda: numpy_plan(W, kb, side, start), repeats=repeats)
    results.append(result("jax", n, n / tp_j, compile_s=cp_j, stage="plan"))
    results.append(result("numpy", n, n / tp_n, stage="plan"))
    pieces_j = jnp.asarray(pn, jnp.float32)
    tc_j = time_call(curv_jax, pieces_j, repeats=repeats)
    tc_n = time_call(lambda: numpy_curvature(pn, t), repeats=repeats)
    samples = n * 4 * m
    results.append(result("jax", n, samples / tc_j, compile_s=cc_j, stage="curvature", samples_per_path=4 * m))
    results.append(result("numpy", n, samples / tc_n, stage="curvature", samples_per_path=4 * m))
    peer = {}
    try:
        import bezier  # noqa: F401

        nb = min(n, 200)
        t0 = time.perf_counter()
        for i in range(nb):
            for c in pn[i]:
                curve = bezier.Curve(np.asfortranarray(c.T), degree=4)
                for tt in t:
                    curve.evaluate_hodograph(float(tt))  # hodograph only (curvature needs more calls)
        dt = time.perf_counter() - t0
        results.append(result("bezier", nb, nb * 4 * m / dt, stage="curvature(hodograph only)"))
        peer["bezier_samples_per_s"] = nb * 4 * m / dt
    except ImportError:
        peer["bezier"] = "not installed"

    keys = {
        "jax_paths_per_s": n / tp_j, "numpy_paths_per_s": n / tp_n, "ratio": tp_n / tp_j,
        "jax_curvature_samples_per_s": samples / tc_j, "numpy_curvature_samples_per_s": samples / tc_n,
        "curvature_ratio": tc_n / tc_j, "batch": n, "samples_per_path": 4 * m,
        "max_abs_diff_control_points": err, "max_rel_diff_curvature": kerr,
        "max_rel_err_kappa_vs_target": kmax_err, "dtype_jax": "float32", "dtype_numpy": "float64", **peer,
    }
    import sys

    out = sys.stderr if args.json else sys.stdout
    print(f"Algorithm 2 planning, batch {n}: jax {n / tp_j:.4g} paths/s, numpy {n / tp_n:.4g} paths/s, "
          f"ratio {tp_n / tp_j:.2f}x  (control points agree to {err:.2g} m)", file=out)
    print(f"curvature, {4 * m} samples/path: jax {samples / tc_j:.4g}/s, numpy {samples / tc_n:.4g}/s, "
          f"ratio {tc_n / tc_j:.2f}x  (agree to {kerr:.2g} rel; sampled max |κ| within {kmax_err:.2g} of κ̄)",
          file=out)
    if not math.isfinite(err) or err > 1e-2:
        print("warning: implementations disagree", file=out)
    emit("paths", results, args.json, **keys)
    return keys


if __name__ == "__main__":
    main()
