"""IDM / MOBIL / adversarial events against closed forms written out in NumPy, hand computations and
kernel-level platoon simulations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxdrive.kernels import idm

NORMAL = idm.driver_params("normal")


def np_idm(v, v_lead, gap, v0, T, s0, a, b, delta):
    """Treiber's IDM written out independently: a (1 - (v/v0)^delta - (s*/s)^2)."""
    s_star = s0 + np.maximum(0.0, v * T + v * (v - v_lead) / (2.0 * np.sqrt(a * b)))
    return a * (1.0 - (v / v0) ** delta - (s_star / gap) ** 2)


@pytest.mark.parametrize("preset", list(idm.PRESETS))
def test_idm_matches_closed_form_on_grid(preset):
    with jax.enable_x64(True):
        p = idm.driver_params(preset)
        v, dv, gap = np.meshgrid(np.linspace(0.0, 40.0, 21), np.linspace(-15.0, 15.0, 13),
                                 np.linspace(0.5, 150.0, 17), indexing="ij")
        want = np_idm(v, v - dv, gap, *(idm.PRESETS[preset][k] for k in ("v0", "T", "s0", "a", "b", "delta")))
        got = np.asarray(idm.idm_accel(jnp.asarray(v), jnp.asarray(v - dv), jnp.asarray(gap), p, a_min=-np.inf))
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
        clipped = np.asarray(idm.idm_accel(jnp.asarray(v), jnp.asarray(v - dv), jnp.asarray(gap), p))
        np.testing.assert_allclose(clipped, np.maximum(want, idm.A_FLOOR), rtol=1e-12, atol=1e-12)


def test_idm_edges_finite_and_free_road():
    v = jnp.array([0.0, 10.0, 30.0, 45.0])
    free = np.asarray(idm.idm_accel(v, jnp.zeros(4), jnp.full(4, jnp.inf), NORMAL))
    np.testing.assert_allclose(free, 1.5 * (1.0 - (np.asarray(v) / 30.0) ** 4), rtol=1e-6)
    zero_gap = np.asarray(idm.idm_accel(v, jnp.zeros(4), jnp.zeros(4), NORMAL))
    assert np.all(np.isfinite(zero_gap)) and np.all(zero_gap == idm.A_FLOOR)
    # leader at infinite speed / infinite gap: finite; standstill behind a standing leader at s0: exactly 0 - a
    assert np.isfinite(float(idm.idm_accel(10.0, jnp.inf, jnp.inf, NORMAL)))
    assert float(idm.idm_accel(0.0, 0.0, 2.0, NORMAL)) == pytest.approx(1.5 * (1.0 - 1.0))


def test_mobil_criteria_hand_computation():
    p = NORMAL  # p = 0.5, a_thr = 0.2, b_safe = 4
    # incentive = (0.5 - -1.0) + 0.5 ((-1.0 - 0.2) + (0.3 - -0.5)) = 1.5 + 0.5 (-0.4) = 1.3
    m = idm.mobil(-1.0, 0.5, 0.2, -1.0, -0.5, 0.3, p)
    assert float(m.incentive) == pytest.approx(1.3)
    assert bool(m.safe) and bool(m.change)
    m = idm.mobil(-1.0, 0.5, 0.2, -4.5, -0.5, 0.3, p)  # new follower would brake at 4.5 > b_safe
    assert not bool(m.safe) and not bool(m.change)
    assert float(m.incentive) == pytest.approx(1.5 + 0.5 * (-4.7 + 0.8))
    m = idm.mobil(0.0, 0.15, 0.0, 0.0, 0.0, 0.0, p)  # gain 0.15 below the threshold 0.2
    assert bool(m.safe) and not bool(m.change)
    selfish = idm.driver_params("aggressive")  # p = 0: only own gain counts (0.15 > 0.05)
    assert bool(idm.mobil(0.0, 0.15, 0.0, -3.0, 0.0, 0.0, selfish).change)


def test_mobil_decision_uses_the_right_gaps():
    # two lanes, front-bumper positions x and lengths: every gap below is measured from positions, each vehicle
    # behind its own leader before and after c's change (brute force), not from the kernel's gap sums
    with jax.enable_x64(True):
        p = idm.driver_params("normal")
        k = [idm.PRESETS["normal"][n] for n in ("v0", "T", "s0", "a", "b", "delta")]
        length = {"c": 5.0, "l": 12.0, "nl": 4.5, "nf": 4.5, "of": 12.0}
        front = {"c": 100.0, "l": 137.0, "nl": 168.0, "nf": 80.0, "of": 58.0}
        speed = {"c": 25.0, "l": 18.0, "nl": 27.0, "nf": 26.0, "of": 24.0}
        lane = {"c": 0, "l": 0, "nl": 1, "nf": 1, "of": 0}

        def gap(back, ahead):  # bumper to bumper: the leader's rear minus the follower's front
            return front[ahead] - length[ahead] - front[back]

        def leader(who, ln, skip=()):
            cand = [o for o in front if o != who and o not in skip and lane[o] == ln and front[o] > front[who]]
            return min(cand, key=lambda o: front[o])

        acc = lambda who, ahead: np_idm(speed[who], speed[ahead], gap(who, ahead), *k)
        a_c, a_c2 = acc("c", leader("c", 0)), acc("c", leader("c", 1))
        a_n, a_n2 = acc("nf", leader("nf", 1)), acc("nf", "c")
        a_o, a_o2 = acc("of", "c"), acc("of", leader("of", 0, skip=("c",)))
        want = (a_c2 - a_c) + 0.5 * ((a_n2 - a_n) + (a_o2 - a_o))
        # the kernel gets only c's four neighbour gaps (to c's own bumpers) and speeds, and c's length
        nb = lambda back, ahead, who: (gap(back, ahead), speed[who])
        m = idm.mobil_decision(speed["c"], nb("c", "l", "l"), nb("c", "nl", "nl"), nb("nf", "c", "nf"),
                               nb("of", "c", "of"), p, length=length["c"], a_min=-np.inf)
        assert float(m.incentive) == pytest.approx(want, rel=1e-12)
        assert bool(m.safe) == (a_n2 >= -4.0)
        assert bool(m.change) == ((a_n2 >= -4.0) and want > 0.2)
        # no followers: only the own gain counts, always safe
        m = idm.mobil_decision(speed["c"], nb("c", "l", "l"), nb("c", "nl", "nl"), (np.inf, 0.0), (np.inf, 0.0), p,
                               length=length["c"])
        assert float(m.incentive) == pytest.approx(a_c2 - a_c, rel=1e-12) and bool(m.safe)
        # keep-right rules (Kesting et al. 2007, European): to the right only the new follower (right lane)
        # counts, threshold a_th - bias; to the left only the old follower (right lane), a_th + bias
        bias = idm.KEEP_RIGHT_BIAS
        for to_right, other, thr in ((True, a_n2 - a_n, 0.2 - bias), (False, a_o2 - a_o, 0.2 + bias)):
            m = idm.mobil_decision(speed["c"], nb("c", "l", "l"), nb("c", "nl", "nl"), nb("nf", "c", "nf"),
                                   nb("of", "c", "of"), p, length=length["c"], a_min=-np.inf, to_right=to_right)
            inc = (a_c2 - a_c) + 0.5 * other
            assert float(m.incentive) == pytest.approx(inc, rel=1e-12)
            assert float(m.margin) == pytest.approx(inc - thr, rel=1e-12)
            assert bool(m.change) == ((a_n2 >= -4.0) and inc > thr)
        # own accelerations given (no overtaking on the right) replace c's IDM ones
        m = idm.mobil_decision(speed["c"], nb("c", "l", "l"), nb("c", "nl", "nl"), nb("nf", "c", "nf"),
                               nb("of", "c", "of"), p, length=length["c"], a_min=-np.inf, to_right=True,
                               own=(0.1, -0.3))
        assert float(m.margin) == pytest.approx(-0.4 + 0.5 * (a_n2 - a_n) - (0.2 - bias), rel=1e-12)


def test_mobil_decision_safety_over_the_manoeuvre():
    # new follower 60 m behind at 27 m/s, c at 25 m/s: acceptable now (IDM >= -b_safe), not 20 s later (20 m)
    d = idm.PRESETS["normal"]
    k = [d[n] for n in ("v0", "T", "s0", "a", "b", "delta")]
    a_now, a_end = np_idm(27.0, 25.0, 60.0, *k), np_idm(27.0, 25.0, 20.0, *k)
    assert a_now >= -4.0 > a_end
    free = (np.inf, 0.0)
    args = (25.0, free, free, (60.0, 27.0), free, NORMAL)
    assert bool(idm.mobil_decision(*args, to_right=True).safe)
    assert bool(idm.mobil_decision(*args, to_right=True, horizon=1.0).safe)
    assert not bool(idm.mobil_decision(*args, to_right=True, horizon=20.0).safe)
    # a leader 20 m ahead in the target lane, 6 m/s slower: safe at the start, caught within 4 s (gap <= 0)
    m = idm.mobil_decision(25.0, free, (20.0, 19.0), free, free, NORMAL, to_right=True, horizon=4.0)
    assert not bool(m.safe) and not bool(m.change)


def _ballistic(x, v, a, dt):
    """Treiber's ballistic update with v >= 0 (a stopping vehicle stops, it does not reverse)."""
    v_new = jnp.maximum(v + a * dt, 0.0)
    return x + 0.5 * (v + v_new) * dt, v_new


@pytest.mark.parametrize("preset", list(idm.PRESETS))
def test_free_road_vehicle_reaches_v0(preset):
    p = idm.driver_params(preset)

    def body(c, _):
        x, v = c
        return _ballistic(x, v, idm.idm_accel(v, 0.0, jnp.inf, p), 0.1), None

    _, v = jax.lax.scan(body, (jnp.asarray(0.0), jnp.asarray(0.0)), None, length=3000)[0]
    assert float(v) == pytest.approx(idm.PRESETS[preset]["v0"], rel=2e-3)


def _ring_scene(key, n=12, lanes=2, ring=600.0, length=5.0):
    """Random scene on a ring: positions, lanes, speeds below the IDM 'comfortable' speed for the gap ahead,
    per-vehicle drivers mixed from the three presets and perturbed by +-20 %."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    base = {f: jnp.stack([idm.PRESETS[q][f] for q in idm.PRESETS]) for f in idm.DriverParams._fields}
    kind = jax.random.randint(k1, (n,), 0, 3)
    scale = jax.random.uniform(k2, (n, len(idm.DriverParams._fields)), minval=0.8, maxval=1.2)
    p = idm.DriverParams(**{f: base[f][kind] * jnp.where(f in ("delta", "politeness"), 1.0, scale[:, i])
                            for i, f in enumerate(idm.DriverParams._fields)})
    slots = jax.random.permutation(k3, jnp.arange(lanes * (n // lanes + 4)))[:n]
    lane = slots % lanes
    x = (slots // lanes).astype(float) * (ring / (n // lanes + 4)) + jax.random.uniform(k4, (n,), maxval=5.0)
    v = jax.random.uniform(jax.random.fold_in(k4, 1), (n,), maxval=1.0) * 0.5 * p.v0
    return x, v, lane, p


def _neighbours(x, lane, target, ring, length):
    """Bumper gap and index of the nearest vehicle ahead of / behind each vehicle in lane `target`."""
    d = (x[None, :] - x[:, None]) % ring  # [i, j]: distance from i forward to j
    same = (lane[None, :] == target[:, None]) & ~jnp.eye(x.shape[0], dtype=bool)
    ahead = jnp.where(same, d, jnp.inf)
    behind = jnp.where(same, (ring - d) % ring, jnp.inf)
    ia, ib = jnp.argmin(ahead, 1), jnp.argmin(behind, 1)
    return jnp.min(ahead, 1) - length, ia, jnp.min(behind, 1) - length, ib


def _ring_run(key, steps=600, dt=0.1, lanes=2, ring=600.0, length=5.0, n=12):
    """IDM + MOBIL on a `lanes`-lane ring for steps * dt seconds; returns the smallest bumper gap seen."""
    x, v, lane, p = _ring_scene(key, n, lanes, ring, length)

    def body(c, t):
        x, v, lane, g_min = c
        g, il, g_of, iof = _neighbours(x, lane, lane, ring, length)
        a = idm.idm_accel(v, v[il], g, p)
        # MOBIL towards the lane to the left (wrapping), one decision every 1 s, staggered per vehicle
        tgt = (lane + 1) % lanes
        g_nl, inl, g_nf, inf_ = _neighbours(x, lane, tgt, ring, length)
        pick = lambda q, i: jax.tree.map(lambda f: f[i], q)
        m = jax.vmap(lambda *a_: idm.mobil_decision(*a_[:5], a_[5], a_[6], a_[7], length=length))(
            v, (g, v[il]), (g_nl, v[inl]), (g_nf, v[inf_]), (g_of, v[iof]), p, pick(p, inf_), pick(p, iof))
        decide = (t % 10 == jnp.arange(n) % 10) & m.change & (g_nl > 0) & (g_nf > 0)
        # one lane change per step (the first deciding vehicle), so two cars never swap into the same gap
        first = decide & (jnp.cumsum(decide) == 1)
        lane = jnp.where(first, tgt, lane)
        a = jnp.where(first, idm.idm_accel(v, v[inl], g_nl, p), a)
        x, v = _ballistic(x, v, a, dt)
        x = x % ring
        g_after = _neighbours(x, lane, lane, ring, length)[0]
        return (x, v, lane, jnp.minimum(g_min, jnp.min(g_after))), jnp.sum(first)

    g0 = jnp.min(_neighbours(x, lane, lane, ring, length)[0])
    (_, v, _, g_min), n_lc = jax.lax.scan(body, (x, v, lane, g0), jnp.arange(steps))
    return g_min, jnp.sum(n_lc), jnp.mean(v)


@pytest.mark.slow  # make test-all: 1024 scenes x 600 steps
def test_idm_mobil_ring_never_collides_over_1000_random_60s_scenes():
    keys = jax.random.split(jax.random.key(11), 1024)
    g_min, n_lc, v_mean = jax.jit(jax.vmap(_ring_run))(keys)
    g_min, n_lc = np.asarray(g_min), np.asarray(n_lc)
    assert np.all(np.isfinite(g_min))
    assert np.all(g_min > 0.0), f"{np.sum(g_min <= 0)} of 1024 scenes collided (min gap {g_min.min():.3f} m)"
    assert n_lc.sum() > 1000  # MOBIL really changes lanes in these scenes
    assert np.all(np.asarray(v_mean) > 1.0)  # and traffic flows


def test_single_lane_platoon_behind_a_braking_leader_never_collides():
    """Leader brakes with the event kernel at the friction limit; IDM followers stop behind it."""
    n, steps, dt = 8, 600, 0.1
    ev = idm.event_params("hard_brake", t0=10.0, decel=20.0)

    def run(key):
        p = idm.driver_params("aggressive", n)
        gaps = jax.random.uniform(key, (n,), minval=20.0, maxval=40.0)
        x = -jnp.cumsum(gaps + 5.0)
        v = jnp.full((n,), 25.0)

        def body(c, t):
            x, v, g_min = c
            g = jnp.concatenate([jnp.array([jnp.inf]), x[:-1] - x[1:] - 5.0])
            a = idm.idm_accel(v, jnp.concatenate([v[:1], v[:-1]]), g, p)
            a0, _, _ = idm.event_command(t * dt, ev, v[0], 0, a[0], mu=0.9)
            x, v = _ballistic(x, v, a.at[0].set(a0), dt)
            return (x, v, jnp.minimum(g_min, jnp.min(x[:-1] - x[1:] - 5.0))), None

        return jax.lax.scan(body, (x, v, jnp.inf), jnp.arange(steps))[0]

    x, v, g_min = jax.vmap(run)(jax.random.split(jax.random.key(3), 256))
    assert np.all(np.asarray(g_min) > 0.0)
    assert np.all(np.asarray(v) >= 0.0) and np.all(np.asarray(v) < 1e-3)  # all stopped, nobody reversed


def test_event_commands():
    mu, g = 0.4, 9.81
    ev = idm.event_params("hard_brake", t0=2.0, duration=3.0, decel=8.0)
    a, lane, on = idm.event_command(1.0, ev, 20.0, 1, 0.25, mu)
    assert (float(a), int(lane), bool(on)) == (0.25, 1, False)
    a, lane, on = idm.event_command(2.5, ev, 20.0, 1, 0.25, mu)
    assert float(a) == pytest.approx(-mu * g) and bool(on)  # 8 m/s^2 clipped to the friction limit
    assert float(idm.event_command(2.5, ev, 0.0, 1, 0.3, mu)[0]) == 0.0  # stopped: no reversing
    assert not bool(idm.event_command(5.0, ev, 20.0, 1, 0.3, mu)[2])  # window [t0, t0 + duration)
    ev = idm.event_params("cut_in", t0=1.0, target_lane=0)
    a, lane, on = idm.event_command(1.0, ev, 20.0, 1, 0.25, mu)
    assert (float(a), int(lane), bool(on)) == (0.25, 0, True)
    ev = idm.event_params("slow", t0=0.0, decel=3.0, target_speed=5.0)
    assert float(idm.event_command(0.0, ev, 20.0, 1, 0.3, 0.9)[0]) == pytest.approx(-3.0)
    assert float(idm.event_command(0.0, ev, 5.5, 1, 0.3, 0.9)[0]) == pytest.approx(-0.5)
    assert float(idm.event_command(0.0, ev, 4.0, 1, 0.3, 0.9)[0]) == 0.0
    s, v = idm.cut_in_placement(100.0, 20.0, 8.0, -3.0)
    assert (float(s), float(v)) == (113.0, 17.0)
    # one compile serves a mixed batch of events
    evs = idm.event_params(jnp.array([0, 1, 2, 3]), t0=0.0, decel=4.0, target_lane=2, target_speed=0.0)
    a, lane, on = jax.vmap(lambda e: idm.event_command(1.0, e, 10.0, 1, 0.5, 0.9))(evs)
    np.testing.assert_allclose(np.asarray(a), [0.5, -4.0, 0.5, -4.0])
    np.testing.assert_array_equal(np.asarray(lane), [1, 1, 2, 1])
    np.testing.assert_array_equal(np.asarray(on), [False, True, True, True])


def test_driver_params_presets_and_batching():
    p = idm.driver_params("aggressive", 5, v0=33.0)
    assert p.v0.shape == (5,) and float(p.v0[0]) == 33.0
    a = idm.driver_params("aggressive")
    t = idm.driver_params("timid")
    assert float(a.T) < float(NORMAL.T) < float(t.T)
    assert float(a.politeness) < float(NORMAL.politeness) < float(t.politeness)
    with pytest.raises(ValueError, match="preset"):
        idm.driver_params("reckless")
    with pytest.raises(ValueError, match="unknown"):
        idm.driver_params("normal", tau=1.0)


def test_sample_drivers_mix_spread_and_determinism():
    key = jax.random.key(5)
    sample = jax.jit(idm.sample_drivers, static_argnums=1)
    p = sample(key, 4000, jnp.array([0.5, 0.3, 0.2]), 0.1)
    assert p.v0.shape == (4000,)
    kinds = np.stack([np.isclose(np.asarray(p.politeness), idm.PRESETS[q]["politeness"])
                      for q in ("normal", "aggressive", "timid")])
    np.testing.assert_allclose(kinds.mean(1), [0.5, 0.3, 0.2], atol=0.03)
    T = np.asarray(p.T)[kinds[1]]  # aggressive headways within +-10 % of the preset
    assert np.all(np.abs(T / idm.PRESETS["aggressive"]["T"] - 1.0) <= 0.1 + 1e-6) and T.std() > 0.01
    np.testing.assert_array_equal(np.asarray(sample(key, 4000, jnp.array([0.5, 0.3, 0.2]), 0.1).v0),
                                  np.asarray(p.v0))
    assert np.all(np.asarray(sample(key, 4000, jnp.array([1.0, 0.0, 0.0]), 0.0).v0) == idm.PRESETS["normal"]["v0"])
