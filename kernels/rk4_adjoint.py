"""Hand-written adjoint of vehicle.rk4_scan (n RK4 steps at a held input) for reverse mode.

``rk4_scan_adjoint`` computes exactly vehicle.rk4_scan; its reverse rule (jax.custom_vjp) saves only the start
state and the input terms. The backward pass walks the n steps again and at each RK4 stage state x_i evaluates
k_i = f(x_i, u) with, by ``how``: "vjp", jax.vjp of f at x_i; "jacobian", the dense Jacobian J_i = df/d(x, u)
(``stage_jacobian``: one jvp with the active variables' tangents vmapped, V_x, V_y, r, psi (+ omega in "full"
mode) and cos delta, sin delta, f_cmd (+ T_R in "full" mode); the other state components do not enter f). The
cotangent lambda of a step's end then goes back through

    c4 = h/6 lambda,  c3 = h/3 lambda + h J4x' c4,  c2 = h/3 lambda + h/2 J3x' c3,  c1 = h/6 lambda + h/2 J2x' c2,
    lambda_start = lambda + sum_i J_ix' c_i,  lambda_u += sum_i J_iu' c_i

(stage states x + h a k_{i-1}, a = 1/2, 1/2, 1; the end x + h/6 (k1 + 2 k2 + 2 k3 + k4)), the standstill hold
and clamp of vehicle.rk4_soa differentiated as they are. f is evaluated with cos/sin of each stage heading
instead of rk4_scan's rotated ones (equal to < 3e-10). The vehicle, tyre and model constants are constants of
the derivative: their cotangents are zero (the plant is not differentiated). Supported: mode "rolling" and
"full", brakes "rear". On XLA:CPU both are slower than jax.grad of rk4_scan with per-stage checkpoints
(docs/performance.md, Gain tuning)"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from . import vehicle as veh

_STATE = {"rolling": (veh.VX, veh.VY, veh.R, veh.PSI), "full": (veh.VX, veh.VY, veh.R, veh.OMEGA, veh.PSI)}
_INPUT = {"rolling": ("cos_delta", "sin_delta", "f_cmd"), "full": ("cos_delta", "sin_delta", "f_cmd", "torque")}


def stage_jacobian(x, ui, mc, vehicle, tyre, mode="rolling", beyond_peak="literal"):
    """(k, J): the 7 derivatives f(x, ui) of vehicle.derivatives (tuple) and J = df/d(active) [7, n_active]
    (active: the state components ``_STATE[mode]`` then the input terms ``_INPUT[mode]``)."""
    sx, su = _STATE[mode], _INPUT[mode]
    a0 = jnp.stack([x[i] for i in sx] + [getattr(ui, f) for f in su])

    def f(a):
        xs = list(x)
        for j, i in enumerate(sx):
            xs[i] = a[j]
        u = ui._replace(**{nm: a[len(sx) + j] for j, nm in enumerate(su)})
        return jnp.stack(veh.derivatives(tuple(xs), u, mc, vehicle, tyre, mode=mode, beyond_peak=beyond_peak))

    k, J = jax.vmap(lambda t: jax.jvp(f, (a0,), (t,)), out_axes=(None, -1))(jnp.eye(a0.shape[0], dtype=a0.dtype))
    return k, J


def _stage_vjp(x, uh, consts, mode, beyond_peak):
    mc, vehicle, tyre = consts
    return jax.vjp(lambda xv, u: jnp.stack(veh.derivatives(_split(xv), u, mc, vehicle, tyre, mode=mode,
                                                         beyond_peak=beyond_peak)), x, uh)


def _step_forward(b, ui, consts, dt, mode, beyond_peak, how):
    """One RK4 step from base b (tuple of 7) at input terms ui: (end state tuple, what its adjoint needs)."""
    mc, vehicle, tyre = consts
    uh, hold_vjp = jax.vjp(lambda u: veh.hold_input(b, u), ui)
    bv = jnp.stack(b)
    ks, Js, x = [], [], bv
    for a in (0.0, 0.5, 0.5, 1.0):
        if a:
            x = bv + (a * dt) * ks[-1]
        if how == "jacobian":
            k, J = stage_jacobian(_split(x), uh, mc, vehicle, tyre, mode, beyond_peak)
        else:
            k, J = _stage_vjp(x, uh, consts, mode, beyond_peak)
        ks.append(k)
        Js.append(J)
    pre = bv + (dt / 6.0) * (ks[0] + 2.0 * ks[1] + 2.0 * ks[2] + ks[3])
    end, clamp_vjp = jax.vjp(lambda o: veh.stop_clamp(_split(o), ui, vehicle, mode), pre)
    return end, (Js, uh, hold_vjp, clamp_vjp)


def _step_back(lam, saved, dt, mode, how):
    """lambda [7] on a step's end -> (lambda on its base [7], lambda on its input terms)."""
    Js, uh, hold_vjp, clamp_vjp = saved
    sx = _STATE[mode]
    lp = clamp_vjp(_split(lam))[0]
    lam_b = lp
    lam_uh = jax.tree.map(jnp.zeros_like, uh)
    back = jnp.zeros_like(lp)  # J_{i+1}x' c_{i+1}: the cotangent on stage i+1's state
    for i, (w, a_next) in reversed(list(enumerate(zip((1.0, 2.0, 2.0, 1.0), (0.5, 0.5, 1.0, 0.0))))):
        c = (w * dt / 6.0) * lp + (a_next * dt) * back
        if how == "jacobian":
            g = jnp.sum(c[:, None] * Js[i], axis=0)  # J_i' c (no dot_general: vmapped it becomes a library call)
            back = jnp.zeros_like(lp).at[jnp.asarray(sx)].set(g[:len(sx)])
            du = uh._replace(**{nm: jnp.zeros_like(getattr(uh, nm)) for nm in uh._fields})
            du = du._replace(**{nm: g[len(sx) + j] for j, nm in enumerate(_INPUT[mode])})
        else:
            back, du = Js[i](c)
        lam_b = lam_b + back
        lam_uh = jax.tree.map(jnp.add, lam_uh, du)
    return lam_b, hold_vjp(lam_uh)[0]


def _split(v):
    return tuple(v[i] for i in range(veh.STATE_DIM))


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4, 5, 6, 7))
def rk4_scan_adjoint(s, ui, consts, dt, n, mode="rolling", beyond_peak="literal", how="vjp"):
    """vehicle.rk4_scan(s, ui, mc, dt, n, vehicle, tyre, mode=mode, beyond_peak=beyond_peak), consts =
    (mc, vehicle, tyre), with the hand-written reverse rule of the module docstring (dt, n, mode static)."""
    mc, vehicle, tyre = consts
    return veh.rk4_scan(s, ui, mc, dt, n, vehicle, tyre, mode=mode, beyond_peak=beyond_peak)


def _fwd(s, ui, consts, dt, n, mode, beyond_peak, how):
    if mode not in _STATE:
        raise ValueError(f"rk4_scan_adjoint: mode must be one of {tuple(_STATE)}, got {mode!r}")
    return rk4_scan_adjoint(s, ui, consts, dt, n, mode, beyond_peak, how), (s, ui, consts)


def _bwd(dt, n, mode, beyond_peak, how, res, g):
    s, ui, consts = res
    saved, b = [], s
    for _ in range(n):  # the n steps again, keeping each one's stage Jacobians
        b, sv = _step_forward(b, ui, consts, dt, mode, beyond_peak, how)
        saved.append(sv)
    lam, lam_u = jnp.stack(g), jax.tree.map(jnp.zeros_like, ui)
    for sv in reversed(saved):
        lam, du = _step_back(lam, sv, dt, mode, how)
        lam_u = jax.tree.map(jnp.add, lam_u, du)
    return _split(lam), lam_u, jax.tree.map(jnp.zeros_like, consts)


rk4_scan_adjoint.defvjp(_fwd, _bwd)
