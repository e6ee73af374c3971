"""Lane-change paths for tracking controllers: validated planning, path tables and projection (docs/model.md §4).

Frame (global): ψ = 0 drives along +X, +Y is to the left, curvature κ = dψ/ds > 0 when turning left.
``side = +1`` is a left lane change, ``side = −1`` a right one. A manoeuvre from ``start = (X0, Y0, ψ0)`` ends
at ``(X0, Y0) + L·(cos ψ0, sin ψ0) + side·W·(−sin ψ0, cos ψ0)`` with heading ψ0 (corrected algorithms).

API
---
``lane_change_table(width, kappa_max, *, algorithm="quartic", variant="corrected", side=+1,
start=(x, y, psi), n=2001, lead_in=0., lead_out=0., n_lead=8) -> LaneChangeTable``
    One call: plan (Algorithm 2 = "quartic", Algorithm 1 = "quadratic") and sample. Jittable: ``algorithm``,
    ``variant``, ``n``, ``n_lead`` are static; ``width``, ``kappa_max``, ``side``, ``start``, lead lengths
    may be traced (and vmapped). With concrete inputs it validates them first (ParameterError); under jit
    it cannot: inputs outside the domain are clipped into it (finite table), see ``in_domain``.
``plan_lane_change(width, kappa_max, *, algorithm, variant, side, start) -> Alg1Plan | Alg2Plan``
    Control points ``plan.pieces`` (P, order+1, 2) in the global frame plus the algorithm's parameters
    (Alg1Plan: phi, psi, L, P1; Alg2Plan: K, L, d, ell, theta, base; both: valid = inputs in the domain).
``path_table(pieces, n=2001, lead_in=0., lead_out=0., n_lead=8) -> LaneChangeTable``
    Sample any list of Bézier pieces; straight lead-in/lead-out segments along the end tangents let a
    vehicle start before and finish after the manoeuvre.
``LaneChangeTable`` (kernels.curves; NamedTuple pytree, arrays (N,) with N = n + 2·n_lead): x, y, heading
    (unwrapped), curvature, s (arc length from the first sample) as kernels.control.PathTable, plus the
    manoeuvre's place on it: start/end (3,) poses, s_begin/s_end (arc length where it starts/ends,
    s_begin = lead_in), length (= s[-1]), i_begin/i_end (sample indices of its first/last point).
``project(table, point) -> Projection(s, lateral_error, heading, curvature, index)``
    Exact nearest point on the table's polyline (all segments; linear interpolation inside the segment;
    straight extrapolation past both ends, curvature 0 there). ``lateral_error`` > 0 when the point is LEFT
    of the path. Differentiable w.r.t. the point; works under vmap. For the ORT controller (§6): project the
    CG to get ψ_t = heading and ρ_ref = curvature, project the preview point (CG + ℓ_s·(cos ψ, sin ψ)) to
    get Δy (take the sign your error convention needs: Δy_right = −lateral_error).
``summary(table, start) -> dict``  measured quantities (host side, floats) for reports and the CLI.
"""

from __future__ import annotations

import math

import jax
import numpy as np

from jaxdrive.errors import ParameterError, check_finite
from jaxdrive.kernels.bezier import (  # noqa: F401  (re-exported API)
    ALG1_KAPPA_W_LIMIT,
    ALG1_MARGIN,
    KAPPA_RANGE,
    WIDTH_RANGE,
    Alg1Plan,
    Alg2Plan,
    in_domain,
    lane_change,
)
from jaxdrive.kernels.bezier import lane_change_table as _lane_change_table_kernel
from jaxdrive.kernels.curves import LaneChangeTable, Projection, path_table, project  # noqa: F401  (re-exported API)
from jaxdrive.params import is_concrete

ALGORITHMS = ("quartic", "quadratic")
VARIANTS = ("corrected", "paper")


def _is_concrete(*xs) -> bool:
    """True when no leaf of the arguments is a JAX tracer (then the inputs can be validated on the host)."""
    return all(is_concrete(v) for v in jax.tree_util.tree_leaves(xs))


START_XY_MAX = 1e6  # |X0|, |Y0| ≤ 1000 km: float32 keeps ~0.1 m there
START_PSI_MAX = 2 * math.pi  # |ψ0| ≤ 2π rad
LEAD_MAX = 1e4  # lead-in/lead-out ≤ 10 km


def validate(width, kappa_max, algorithm="quartic", variant="corrected", side=1.0, start=(0.0, 0.0, 0.0),
             lead_in=0.0, lead_out=0.0):
    """Raise ParameterError for inputs outside the planners' domain (kernels.bezier.in_domain); returns nothing.

    width W ∈ WIDTH_RANGE = [0.1, 100] m, kappa_max κ̄ ∈ KAPPA_RANGE = [1e-4, 10] 1/m (Algorithm 1 also
    W·κ̄ < 6√3), side ±1, start (x, y, ψ) with |x|, |y| ≤ 1e6 m and |ψ| ≤ 2π, lead_in/lead_out ∈ [0, 1e4] m.
    Scalars or arrays (every element checked).
    """
    if algorithm not in ALGORITHMS:
        raise ParameterError("algorithm", f"one of {ALGORITHMS}", algorithm)
    if variant not in VARIANTS:
        raise ParameterError("variant", f"one of {VARIANTS}", variant)
    if algorithm == "quadratic" and variant != "corrected":
        raise ParameterError("variant", "'corrected' for algorithm 'quadratic' (Algorithm 1)", variant)
    lo, hi = WIDTH_RANGE
    w = _check_array("width", width, f"in [{lo:g}, {hi:g}] (lane width W in m)", lambda a: (a >= lo) & (a <= hi))
    lo, hi = KAPPA_RANGE
    k = _check_array("kappa_max", kappa_max, f"in [{lo:g}, {hi:g}] (maximum curvature in 1/m)",
                     lambda a: (a >= lo) & (a <= hi))
    if algorithm == "quadratic":
        wk = np.broadcast_arrays(w, k)
        bad = wk[0] * wk[1] >= ALG1_KAPPA_W_LIMIT * ALG1_MARGIN
        if np.any(bad):
            i = np.flatnonzero(bad.ravel())[0]
            wi, ki = float(wk[0].ravel()[i]), float(wk[1].ravel()[i])
            raise ParameterError(
                "kappa_max", f"< 6*sqrt(3)/W = {ALG1_KAPPA_W_LIMIT / wi:.6g} for Algorithm 1 with W = {wi:g} "
                "(no joint quadratic path reaches a larger curvature)", ki)
    _check_array("side", side, "+1 (left) or -1 (right)", lambda a: np.abs(a) == 1)
    try:
        st = np.asarray(start, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError("start", "three finite numbers (x, y, psi)", start) from None
    if st.shape[-1:] != (3,) or not np.all(np.isfinite(st)):
        raise ParameterError("start", "three finite numbers (x, y, psi)", start)
    if np.any(np.abs(st[..., :2]) > START_XY_MAX):
        raise ParameterError("start", f"a position with |x|, |y| <= {START_XY_MAX:g} m", start)
    if np.any(np.abs(st[..., 2]) > START_PSI_MAX):
        raise ParameterError("start", "a heading psi with |psi| <= 2*pi rad", start)
    _check_array("lead_in", lead_in, f"in [0, {LEAD_MAX:g}] m", lambda a: (a >= 0) & (a <= LEAD_MAX))
    _check_array("lead_out", lead_out, f"in [0, {LEAD_MAX:g}] m", lambda a: (a >= 0) & (a <= LEAD_MAX))


def _check_array(name, value, requirement, ok):
    """Scalar or array check: finite and ok(value) everywhere, else ParameterError with the first bad value."""
    if isinstance(value, (str, bytes, bool)) or value is None:
        raise ParameterError(name, "a number", value)
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(name, "a number", value) from None
    if a.ndim == 0:
        check_finite(name, value)
        if not ok(a):
            raise ParameterError(name, requirement, value)
        return a
    fin = np.isfinite(a)
    if not np.all(fin):
        raise ParameterError(name, "a finite number", float(a[~fin].ravel()[0]))
    good = ok(a)
    if not np.all(good):
        raise ParameterError(name, requirement, float(a[~good].ravel()[0]))
    return a


_JIT = {}


def _jitted(name):
    """Compiled kernels (eager dispatch of the many small ops costs seconds on the CLI)."""
    if name not in _JIT:
        if name == "plan":
            _JIT[name] = jax.jit(lane_change, static_argnames=("algorithm", "variant"))
        elif name == "table":
            _JIT[name] = jax.jit(path_table, static_argnames=("n", "n_lead"))
        else:
            _JIT[name] = jax.jit(_lane_change_table_kernel, static_argnames=("algorithm", "variant", "n", "n_lead"))
    return _JIT[name]


def plan_lane_change(width, kappa_max, *, algorithm="quartic", variant="corrected", side=1.0,
                     start=(0.0, 0.0, 0.0)):
    """Validated Algorithm 1/2 plan (control points + parameters) in the global frame."""
    if _is_concrete(width, kappa_max, side, start):
        validate(width, kappa_max, algorithm, variant, side, start)
        start = np.asarray(start, dtype=float)
        return _jitted("plan")(width, kappa_max, algorithm=algorithm, variant=variant, side=side, start=start)
    return lane_change(width, kappa_max, algorithm, variant, side, start)


def lane_change_table(width, kappa_max, *, algorithm="quartic", variant="corrected", side=1.0,
                      start=(0.0, 0.0, 0.0), n=2001, lead_in=0.0, lead_out=0.0, n_lead=8) -> LaneChangeTable:
    """Plan and sample a lane change (validated when inputs are concrete); see the module docstring."""
    if _is_concrete(width, kappa_max, side, start, lead_in, lead_out):
        validate(width, kappa_max, algorithm, variant, side, start, lead_in, lead_out)
        fn = _jitted("lane_change_table")
    else:
        fn = _lane_change_table_kernel
    return fn(width, kappa_max, algorithm=algorithm, variant=variant, side=side, start=start, n=n,
              lead_in=lead_in, lead_out=lead_out, n_lead=n_lead)


def table_jit(pieces, n=2001, lead_in=0.0, lead_out=0.0, n_lead=8) -> LaneChangeTable:
    """Compiled path_table (same arguments)."""
    return _jitted("table")(pieces, n=n, lead_in=lead_in, lead_out=lead_out, n_lead=n_lead)


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def summary(table: LaneChangeTable, start=None) -> dict:
    """Measured quantities of the manoeuvre part of a table (floats): curvature, offsets, headings, length."""
    st = np.asarray(table.start if start is None else start, dtype=float)
    sel = slice(int(table.i_begin), int(table.i_end) + 1)
    kap = np.asarray(table.curvature, dtype=float)[sel]
    end = np.asarray(table.end, dtype=float)
    t0 = np.array([math.cos(st[2]), math.sin(st[2])])
    n0 = np.array([-t0[1], t0[0]])
    dv = end[:2] - st[:2]
    head = np.asarray(table.heading, dtype=float)[sel]
    return {
        "max_curvature": float(np.max(np.abs(kap))),
        "longitudinal_length": float(dv @ t0),
        "lateral_offset": float(dv @ n0),
        "start_heading_error_deg": math.degrees(_wrap(head[0] - st[2])),
        "end_heading_error_deg": math.degrees(_wrap(head[-1] - st[2])),
        "start_curvature": float(kap[0]),
        "end_curvature": float(kap[-1]),
        "arc_length": float(table.s_end) - float(table.s_begin),
        "n_samples": int(table.i_end) - int(table.i_begin) + 1,
    }


def plan_parameters(plan) -> dict:
    """The algorithm's parameters as floats (Alg. 1: phi, psi, L, P1; Alg. 2: K, L, d, ell, theta)."""
    if isinstance(plan, Alg1Plan):
        return {"phi": float(plan.phi), "psi": float(plan.psi), "L": float(plan.L),
                "P1": [float(v) for v in np.asarray(plan.P1)]}
    return {"K": float(plan.K), "L": float(plan.L), "d": float(plan.d), "ell": float(plan.ell),
            "theta": float(plan.theta)}
