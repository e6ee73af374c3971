"""Transitions/s of batched Q-learning on the traffic MDP: JAX (N = 1, 1024, 16384) vs a NumPy vectorised
implementation and a plain Python single-rollout loop of the same MDP, in the same run.

One transition = one rollout step: ε-greedy action, features/reward, HV move, spawning, all TV moves,
TD target with the expected-state bootstrap, Q update. Compile time excluded from the rate, reported as compile_s.

"jax-sharded" splits the N rollouts over one host device per core (``QL.sharded_train_steps``; the
(target sum, count) pairs are all-reduced every step, one replicated Q table). XLA:CPU runs each fusion on
one thread, so this is how the second core gets used; it runs in a child process because the host device
count must be fixed before JAX starts. It also reports ``train_seconds``: wall time (compile included) of
the default training (1500 steps × 1024 rollouts) per style with the failure count of its own predicates.

    python experiments/bench/qlearning.py [--quick] [--json] [--no-sharded]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import time

import jax
import numpy as np
from harness import emit, result, time_and_compile
from jax.sharding import Mesh
from jaxdrive.kernels import qlearning as QL

from jaxdrive import mdp

P_TV = np.array([0.2522, 0.2126, 0.1494, 0.1936, 0.1922])
W1 = np.array([0.075, -0.625, 0.0, -0.05, -0.05, 0.0, 0.05, 0.0, -0.15])
OFFS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]  # FL FC FR L R BL BC BR


# ------------------------------------------------------------------------------------ NumPy vectorised

class NumpyQL:
    """Same MDP on (N, 5, n) bool windows, colour-class TV moves, averaged simultaneous updates."""

    def __init__(self, n_env, n=5, seed=0):
        self.n, self.N = n, n_env
        self.rng = np.random.default_rng(seed)
        self.q = np.zeros((3, 320, 5))
        self.win = self.rng.random((n_env, 5, n)) < 0.3
        self.lane = self.rng.integers(0, n, n_env)
        self.win[np.arange(n_env), 2, self.lane] = False
        self.t = np.zeros(n_env, int)
        self.phase = self.rng.integers(0, 15, n_env)

    def nbrs(self, win, lane):
        n = self.n
        pad = np.zeros((self.N, 5, n + 2), bool)
        pad[:, :, 1:-1] = win
        e = np.arange(self.N)
        return np.stack([pad[e, 2 + dr, lane + 1 + dl] for dr, dl in OFFS], 1).astype(int)

    def index(self, c, lane):
        n = self.n
        b = (c * (1 << np.arange(7, -1, -1))).sum(1)
        left = c[:, 1] * 16 + c[:, 2] * 8 + c[:, 4] * 4 + c[:, 6] * 2 + c[:, 7]
        right = 288 + c[:, 0] * 16 + c[:, 1] * 8 + c[:, 3] * 4 + c[:, 5] * 2 + c[:, 6]
        return np.where(lane == 0, left, np.where(lane == n - 1, right, 32 + b))

    def step(self):
        n, N, rng = self.n, self.N, self.rng
        e = np.arange(N)
        kappa = ((self.t + self.phase) // 5) % 3
        c = self.nbrs(self.win, self.lane)
        s = self.index(c, self.lane)
        qs = self.q[kappa, s]
        greedy = qs >= qs.max(1, keepdims=True)
        explore = (rng.random(N) < 0.08) & ~greedy.all(1)
        m = np.where(explore[:, None], ~greedy, greedy)
        a = np.argmax(m * rng.random((N, 5)), 1)
        bad = ((a == 1) & (c[:, 1] == 1)) | ((a == 2) & (c[:, 6] == 1)) | (
            (a == 3) & ((self.lane == 0) | (c[:, 3] == 1))) | ((a == 4) & ((self.lane == n - 1) | (c[:, 4] == 1)))
        inner = np.where(kappa == 0, 3, np.where(kappa == 2, 4, -1))
        ft = np.where(a == 3, c[:, 0], c[:, 2])
        over = (kappa != 1) & (a == inner) & ~bad & (ft != c[:, 1])
        r = W1[[2, 0, 1, 3, 4]][a] + W1[6] * over + W1[7] * ((c[:, 1] == 1) & ~bad) + W1[8] * bad
        # expected next state
        cn = np.zeros_like(c)
        cn[a == 0] = c[a == 0]
        for act, mp in ((1, {3: 0, 4: 2, 5: 3, 7: 4}), (2, {0: 3, 2: 4, 3: 5, 4: 7}),
                        (3, {1: 0, 2: 1, 6: 5, 7: 6}), (4, {0: 1, 1: 2, 5: 6, 6: 7})):
            sel = a == act
            for dst, src in mp.items():
                cn[sel, dst] = c[sel, src]
        ln = np.clip(self.lane + (a == 4) - (a == 3), 0, n - 1)
        sn = self.index(cn, ln)
        target = r + 0.5 * np.where(bad, 0.0, self.q[kappa, sn].max(1))
        sa = (kappa * 320 + s) * 5 + a
        tsum = np.bincount(sa, target, 4800)
        cnt = np.bincount(sa, None, 4800)
        qf = self.q.reshape(-1)
        hit = cnt > 0
        qf[hit] += 0.75 * (tsum[hit] / cnt[hit] - qf[hit])
        # environment
        win = self.win.copy()
        acc, brk = a == 1, a == 2
        win[acc, 1:] = self.win[acc, :-1]
        win[acc, 0] = False
        win[brk, :-1] = self.win[brk, 1:]
        win[brk, 4] = False
        for row, sel in ((0, acc), (4, brk)):
            k = rng.integers(0, n, N)
            pr = rng.random((N, n))
            rank = pr.argsort(1).argsort(1)
            win[sel, row] = (rank < k[:, None])[sel]
        pend = win.copy()  # TVs that exist after step 2 move in step 4
        for row in (0, 4):
            v = n - win[:, row].sum(1)
            k = (rng.random(N) * np.maximum(v, 1)).astype(int)
            pr = np.where(win[:, row], 2.0, rng.random((N, n)))
            rank = pr.argsort(1).argsort(1)
            win[:, row] |= rank < k[:, None]
        lane = ln
        hv = np.zeros_like(win)
        hv[e, 2, lane] = True
        vac = np.zeros_like(win)
        order = rng.permutation(5) if rng.random() < 0.5 else np.arange(5)
        col = (np.arange(5)[:, None] + 2 * np.arange(n)[None, :]) % 5
        for k in order:
            cls = (col == k)[None] & pend
            blocked = win | vac | hv
            fb = np.pad(blocked, ((0, 0), (1, 1), (1, 1)), constant_values=False)
            fb[:, :, 0] = fb[:, :, -1] = True
            ok = np.stack([np.ones_like(win), ~fb[:, :-2, 1:-1], ~fb[:, 2:, 1:-1], ~fb[:, 1:-1, :-2],
                           ~fb[:, 1:-1, 2:]], -1)
            w = ok * P_TV
            u = rng.random(win.shape)[..., None] * w.sum(-1, keepdims=True)
            mv = (np.cumsum(w, -1) <= u).sum(-1)
            for code, (dr, dl) in ((1, (-1, 0)), (2, (1, 0)), (3, (0, -1)), (4, (0, 1))):
                go = cls & (mv == code)
                win &= ~go
                vac |= go
                sh = np.zeros_like(win)
                src = go[:, max(0, -dr):5 - max(0, dr), max(0, -dl):n - max(0, dl)]
                sh[:, max(0, dr):5 - max(0, -dr), max(0, dl):n - max(0, -dl)] = src
                win |= sh
        self.win, self.lane, self.t = win, lane, self.t + 1
        done = bad | (self.t >= 200)
        if done.any():
            nd = int(done.sum())
            self.win[done] = rng.random((nd, 5, n)) < 0.3
            self.lane[done] = rng.integers(0, n, nd)
            self.win[np.flatnonzero(done), 2, self.lane[done]] = False
            self.t[done] = 0


# --------------------------------------------------------------------------------- plain Python loop

def python_loop(n_steps, n=5, seed=0):
    """One rollout, one transition at a time, TVs moved in a uniformly random sequential order."""
    rnd = random.Random(seed)
    q = [[[0.0] * 5 for _ in range(320)] for _ in range(3)]
    win = [[rnd.random() < 0.3 for _ in range(n)] for _ in range(5)]
    lane = rnd.randrange(n)
    win[2][lane] = False
    t, phase = 0, rnd.randrange(15)
    w = W1.tolist()  # plain floats and constant tables hoisted out of the loop
    w_act = [w[2], w[0], w[1], w[3], w[4]]
    p_tv = P_TV.tolist()
    inner_of = {0: 3, 1: -1, 2: 4}
    moves = {0: {i: i for i in range(8)}, 1: {3: 0, 4: 2, 5: 3, 7: 4}, 2: {0: 3, 2: 4, 3: 5, 4: 7},
             3: {1: 0, 2: 1, 6: 5, 7: 6}, 4: {0: 1, 1: 2, 5: 6, 6: 7}}

    def nb(w, ln):
        return [int(w[2 + dr][ln + dl]) if 0 <= ln + dl < n else 0 for dr, dl in OFFS]

    def idx(c, ln):
        if ln == 0:
            return c[1] * 16 + c[2] * 8 + c[4] * 4 + c[6] * 2 + c[7]
        if ln == n - 1:
            return 288 + c[0] * 16 + c[1] * 8 + c[3] * 4 + c[5] * 2 + c[6]
        return 32 + sum(x << (7 - i) for i, x in enumerate(c))

    for _ in range(n_steps):
        kappa = ((t + phase) // 5) % 3
        c = nb(win, lane)
        s = idx(c, lane)
        qs = q[kappa][s]
        mx = max(qs)
        g = [i for i in range(5) if qs[i] >= mx]
        o = [i for i in range(5) if qs[i] < mx]
        a = rnd.choice(o) if (o and rnd.random() < 0.08) else rnd.choice(g)
        bad = (a == 1 and c[1]) or (a == 2 and c[6]) or (a == 3 and (lane == 0 or c[3])) or (
            a == 4 and (lane == n - 1 or c[4]))
        inner = inner_of[kappa]
        over = kappa != 1 and a == inner and not bad and (c[0] if a == 3 else c[2]) != c[1]
        r = w_act[a] + w[6] * over + w[7] * bool(c[1] and not bad) + w[8] * bool(bad)
        mp = moves[a]
        cn = [0] * 8
        for d_, s_ in mp.items():
            cn[d_] = c[s_]
        ln = min(max(lane + (a == 4) - (a == 3), 0), n - 1)
        target = r + (0.0 if bad else 0.5 * max(q[kappa][idx(cn, ln)]))
        q[kappa][s][a] += 0.75 * (target - q[kappa][s][a])
        if a == 1:
            win = [[False] * n] + win[:-1]
        elif a == 2:
            win = win[1:] + [[False] * n]
        if a in (1, 2):
            row = 0 if a == 1 else 4
            for l_ in rnd.sample(range(n), rnd.randrange(n)):
                win[row][l_] = True
        for row in (0, 4):
            vac = [l_ for l_ in range(n) if not win[row][l_]]
            if vac:
                for l_ in rnd.sample(vac, rnd.randrange(len(vac))):
                    win[row][l_] = True
        lane = ln
        tvs = [(r_, l_) for r_ in range(5) for l_ in range(n) if win[r_][l_]]
        rnd.shuffle(tvs)
        vacated = set()
        for r_, l_ in tvs:
            opts, wts = [(r_, l_)], [p_tv[0]]
            for k, (dr, dl) in enumerate(((-1, 0), (1, 0), (0, -1), (0, 1)), 1):
                rr, ll = r_ + dr, l_ + dl
                if not 0 <= ll < n:
                    continue
                if 0 <= rr < 5 and (win[rr][ll] or (rr, ll) in vacated or (rr, ll) == (2, lane)):
                    continue
                opts.append((rr, ll))
                wts.append(p_tv[k])
            rr, ll = rnd.choices(opts, wts)[0]
            if (rr, ll) != (r_, l_):
                win[r_][l_] = False
                vacated.add((r_, l_))
                if 0 <= rr < 5:
                    win[rr][ll] = True
        t += 1
        if bad or t >= 200:
            win = [[rnd.random() < 0.3 for _ in range(n)] for _ in range(5)]
            lane = rnd.randrange(n)
            win[2][lane] = False
            t = 0
    return q


# ------------------------------------------------------------------------------------------- main

def _sharded_child(quick: bool):
    """Run inside a process started with one host device per core: jax-sharded rate and default training."""
    mesh = Mesh(np.array(jax.devices()), ("rollouts",))
    params = mdp.make_params(np.asarray(mdp.STYLES["overtaking"]))
    n_env, k = (1024, 50) if quick else (16384, 100)
    st = QL.init_learner(jax.random.key(0), n_env, params, 5)
    dt, comp = time_and_compile(QL.sharded_train_steps(mesh, k, 5), st, params, repeats=3)
    out = [result("jax-sharded", n_env, n_env * k / dt, compile_s=comp, steps=k, devices=len(jax.devices()))]
    print(json.dumps(out))


def _run_sharded(quick: bool):
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={os.cpu_count() or 1}")
    cmd = [sys.executable, os.path.abspath(__file__), "--sharded-child"] + (["--quick"] if quick else [])
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return json.loads(p.stdout.strip().splitlines()[-1])


def _train_times(quick: bool):
    """Default training per style: wall seconds including compile, and failures of the style's predicates."""
    times = {}
    for style in ("overtaking", "tailgating"):
        t0 = time.perf_counter()
        res = mdp.train(style, steps=300 if quick else 1500, envs=1024, seed=0, progress=False)
        times[style] = {"seconds": round(time.perf_counter() - t0, 2),
                        "style_failures": int(res.metrics["style_failures"])}
    return times


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--no-sharded", action="store_true", help="skip the jax-sharded child process")
    ap.add_argument("--sharded-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.sharded_child:
        return _sharded_child(args.quick)
    say = sys.stderr if args.json else sys.stdout
    train = _train_times(args.quick)  # first, so that its compile time is not warmed by the runs below
    print(f"default training (compile included): {train}", file=say)
    sizes = [1, 1024] if args.quick else [1, 1024, 16384]
    steps = {1: 200, 1024: 50, 16384: 20} if args.quick else {1: 2000, 1024: 200, 16384: 100}
    params = mdp.make_params(np.asarray(mdp.STYLES["overtaking"]))
    out = []
    for n_env in sizes:
        k = steps[n_env]
        st = QL.init_learner(jax.random.key(0), n_env, params, 5)
        f = jax.jit(lambda s, p, k=k: QL.train_steps(s, p, k, 5))
        dt, comp = time_and_compile(f, st, params, repeats=3)
        out.append(result("jax", n_env, n_env * k / dt, compile_s=comp, steps=k))
    jax_big = out[-1]["per_s"]
    if not args.no_sharded:
        out += _run_sharded(args.quick)
    best = max(r["per_s"] for r in out if r["n"] == out[len(sizes) - 1]["n"])
    n_np = 1024 if args.quick else 16384
    sim = NumpyQL(n_np)
    sim.step()
    reps = 3 if args.quick else 5
    t0 = time.perf_counter()
    for _ in range(reps):
        sim.step()
    out.append(result("numpy", n_np, n_np * reps / (time.perf_counter() - t0), steps=reps))
    n_py = 500 if args.quick else 5000
    t0 = time.perf_counter()
    python_loop(n_py)
    out.append(result("python", 1, n_py / (time.perf_counter() - t0), steps=n_py))
    np_rate, py_rate = out[-2]["per_s"], out[-1]["per_s"]
    n_big = out[len(sizes) - 1]["n"]
    print(f"jax N={n_big}: {jax_big:.3g} tr/s = {jax_big / np_rate:.1f}× numpy, {jax_big / py_rate:.0f}× python; "
          f"best (jax / jax-sharded): {best:.3g} tr/s = {best / np_rate:.1f}× numpy, {best / py_rate:.0f}× python",
          file=say)
    return emit("transitions", out, args.json, issue=5, bench="qlearning", ratio_numpy=jax_big / np_rate,
                ratio_python=jax_big / py_rate, best_ratio_numpy=best / np_rate, best_ratio_python=best / py_rate,
                train_seconds=train)


if __name__ == "__main__":
    main()
