"""Largest stable RK4 step of the single-track model, per mode ("full", "rolling") and speed (5, 10, 20 m/s).

Measured: bisection on dt; a dt is stable if, from straight driving at speed V with a tiny perturbation
(V_y = 2e-6 V, r = 5e-6 rad/s, wheel 1e-6 fast), 400 RK4 steps (T_R = 0, delta = 0) stay finite and the
perturbation does not grow. (With large perturbations, e.g. 1 % wheel slip, the tyre saturation bounds the
growth into a limit cycle, so a "does not blow up" test passes up to ~2x these steps; the numbers here
are the small-signal limit, the one that matters for accuracy.)
Predicted: the largest dt with |R(lambda dt)| <= 1 for every eigenvalue of the
Jacobian at straight driving, R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24 (float64 throughout).

    python experiments/stability.py [--out out/stability] [--quick]
"""

from __future__ import annotations

import argparse
import sys
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jaxdrive.kernels import vehicle as V

from jaxdrive.files import write_json
from jaxdrive.params import TyreParams, VehicleParams

SPEEDS = (5.0, 10.0, 20.0)
STEPS = 400


@partial(jax.jit, static_argnames=("mode",))
def _final(x0, dt, veh, ty, mode):
    u = jnp.zeros(2, x0.dtype)
    return jax.lax.scan(lambda x, _: (V.rk4_step(x, u, dt, veh, ty, mode=mode), None), x0, None, length=STEPS)[0]


def _perturbation(x, v, rw):
    return np.abs(x[V.VY]) / v + np.abs(x[V.R]) + np.abs(x[V.OMEGA] * rw - x[V.VX]) / v


def measured_max_dt(mode, v, veh, ty, iters=40):
    x0 = np.array(V.initial_state(v, vehicle=veh))
    x0[V.VY], x0[V.R], x0[V.OMEGA] = 2e-6 * v, 5e-6, (1 + 1e-6) * v / veh.wheel_radius
    p0 = _perturbation(x0, v, veh.wheel_radius)

    def stable(dt):
        x = np.asarray(_final(jnp.asarray(x0), jnp.float64(dt), veh, ty, mode))
        return bool(np.all(np.isfinite(x))) and _perturbation(x, v, veh.wheel_radius) <= p0

    lo, hi = 1e-6, 2.0
    if stable(hi):
        return hi
    for _ in range(iters):  # geometric bisection
        mid = np.sqrt(lo * hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return lo


def predicted_max_dt(mode, v, veh, ty):
    x = V.initial_state(v, vehicle=veh)
    J = np.asarray(jax.jacfwd(lambda x: V.single_track(x, jnp.zeros(2), veh, ty, mode=mode))(x))[:4, :4]
    lam = np.linalg.eigvals(J)
    lam = lam[np.abs(lam) > 1e-9]
    R = lambda z: np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24)
    dts = np.geomspace(1e-6, 2.0, 20001)
    ok = np.array([np.all(R(lam * dt) <= 1 + 1e-12) for dt in dts])
    first_bad = np.argmin(ok) if not ok.all() else len(dts)
    return float(dts[first_bad - 1]), lam


def main(out_dir="out/stability", quick=False):
    veh, ty = VehicleParams(), TyreParams()
    rows = []
    with jax.enable_x64(True):
        for mode in V.MODES:
            for v in SPEEDS[:1] if quick else SPEEDS:
                meas = measured_max_dt(mode, v, veh, ty, iters=12 if quick else 40)
                pred, lam = predicted_max_dt(mode, v, veh, ty)
                rows.append({"mode": mode, "speed_m_s": v, "max_stable_dt_s": meas, "predicted_dt_s": pred,
                             "fastest_eigenvalue_1_s": float(-np.abs(lam).max()), "steps_checked": STEPS})
                print(f"{mode:>7} V={v:4.0f} m/s  max stable dt {meas * 1e3:8.3f} ms  (linear prediction "
                      f"{pred * 1e3:8.3f} ms, |lambda|max {np.abs(lam).max():8.1f} 1/s)", file=sys.stderr)
    out = {"rows": rows, "integrator": "classical RK4", "criterion": __doc__.split("\n\n")[1].replace("\n", " ")}
    write_json(f"{out_dir}/stability.json", out)
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/stability")
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    main(a.out, a.quick)
