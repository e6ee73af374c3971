"""`jaxdrive sweep`: spec parsing, row order, bit-for-bit agreement with `jaxdrive train`,
independence from chunk/device mates, batched value iteration, no recompiles, clear errors before work."""

import itertools
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow.parquet as pq
import pytest
from jaxdrive.kernels import qlearning as QL
from jaxdrive.kernels import traffic as T
from kill_helpers import cli_env, kill_when, run_cli

from jaxdrive import cli, mdp
from jaxdrive.workflows import sweep
from jaxdrive.workflows.sweep import closed_loop as CL

W1 = [0.075, -0.625, 0, -0.05, -0.05, 0, 0.05, 0, -0.15]
W2 = [0.05, -0.5, 0, -0.025, -0.025, 0, 0.025, 0.225, -0.15]
# an example spec, sized down (steps / envs) so that the suite stays fast
EXAMPLE = {"style": "overtaking", "steps": 20, "envs": 32, "curve_every": 10, "eval_episodes": 4,
           "axes": {"weights": [W1, W2], "alpha": [0.75], "seed": [0, 1]}}
TOML = """style = "overtaking"
steps = 20
envs = 32
curve_every = 10
eval_episodes = 4
[axes]
weights = [[0.075, -0.625, 0, -0.05, -0.05, 0, 0.05, 0, -0.15],
           [0.05, -0.5, 0, -0.025, -0.025, 0, 0.025, 0.225, -0.15]]
alpha = [0.75]
seed = [0, 1]
"""


def test_example_spec_json_toml_rows_and_bit_for_bit_with_train(tmp_path):
    (tmp_path / "s.json").write_text(json.dumps(EXAMPLE))
    (tmp_path / "s.toml").write_text(TOML)
    a, b = sweep.load_spec(tmp_path / "s.json"), sweep.load_spec(tmp_path / "s.toml")
    assert a.raw == b.raw and a.n_learners == 4
    s = sweep.run(a, tmp_path / "out", progress=False)
    assert s["complete"] and s["n_learners"] == 4
    t = pq.read_table(tmp_path / "out" / "results.parquet").to_pydict()
    rows = list(itertools.product(range(2), [0.75], [0, 1]))  # itertools.product order, last axis fastest
    assert [(w, al, sd) for w, al, sd in zip(t["weights_index"], t["alpha"], t["seed"])] == rows
    pol = np.load(tmp_path / "out" / "policies.npy")
    assert pol.shape == (4, 3, 320) and pol.dtype.kind == "i"
    csv = (tmp_path / "out" / "results.csv").read_text().splitlines()[0]
    assert "agreement_with_exact" in csv
    for i, (w, _, seed) in enumerate(rows):
        # chunks of 10 steps: the chunk program of test_train_cli's runs (a train result does not depend on it)
        r = mdp.train(weights=[W1, W2][w], steps=20, envs=32, seed=seed, progress=False, chunk=10)
        m = r.metrics
        np.testing.assert_array_equal(pol[i], m["policy"])
        assert t["agreement_with_exact"][i] == m["agreement_with_exact"]
        assert t["visited_states"][i] == m["visited_states"] and t["episodes"][i] == m["episodes"]
        assert [t[f"fail_{p}"][i] for p in sweep.PREDICATES] == [m["behaviour_failures"][p] for p in sweep.PREDICATES]
        assert t["style_failures"][i] == m["style_failures"]  # overtaking predicates for both weight rows
    for i, (w, _, _) in enumerate(rows):  # certification recomputed from policies.npy and the NumPy solve
        _, ropt, _ = _np_exact(np.asarray([W1, W2][w]), 0.5, 5)
        vis = pol[i] >= 0
        greedy = np.where(vis, pol[i], MAINTAIN)  # an unvisited row of Q is all zero: first argmax = maintain
        ok = np.take_along_axis(ropt, greedy[..., None].astype(np.int64), -1)[..., 0]
        assert t["visited_states"][i] == vis.sum() > 0
        assert t["agreement_with_exact"][i] == (ok & vis).sum() / vis.sum()
        assert t["agreement_all_states"][i] == ok.sum() / ok.size
    curves = pq.read_table(tmp_path / "out" / "curves.parquet").to_pydict()
    assert len(curves["learner"]) == 4 * 2 and curves["steps"][:2] == [10, 20]
    # the last curve point is the final policy: its agreement equals the table's
    assert np.asarray(curves["agreement_with_exact"])[1::2].tolist() == t["agreement_with_exact"]


def test_q_tables_equal_train_and_chunk_mates_do_not_matter(tmp_path):
    spec = sweep.load_spec({**EXAMPLE, "axes": {"mix": {"styles": ["overtaking", "tailgating"],
                                                       "values": [0, 0.5]}, "gamma": [0.5, 0.8]}})
    idx = np.arange(spec.n_learners)
    full = sweep.run_chunk(spec, (5, 32, "expected"), sweep.learner_configs(spec, idx))
    # learner 3 first, beside other mates (a chunk of the same size: the same compiled program)
    moved = sweep.run_chunk(spec, (5, 32, "expected"), sweep.learner_configs(spec, idx[[3, 0, 0, 0]]))
    for k in ("q", "policy", "counts", "returns", "fails", "episodes"):
        np.testing.assert_array_equal(full[k][3], moved[k][0])
    cfg = sweep.learner_configs(spec, idx)
    w = 0.5 * np.asarray(W1) + 0.5 * np.asarray(W2)  # mix 0.5, gamma 0.8 (row 1 × 2 + 1)
    np.testing.assert_allclose(cfg["weights"][3], w, rtol=0, atol=1e-15)
    assert cfg["gamma"][3] == 0.8
    r = mdp.train(weights=cfg["weights"][3].tolist(), steps=20, envs=32, seed=0, gamma=0.8, progress=False,
                  evaluate_policy=False, chunk=10)
    np.testing.assert_array_equal(full["q"][3], r.q)


def test_resume_and_chunk_size_give_identical_results(tmp_path):
    spec = {**EXAMPLE, "chunk": 3}  # two chunks, the second padded
    part = sweep.run(spec, tmp_path / "a", progress=False, max_chunks=1)
    assert not part["complete"] and part["chunks_done"] == 1
    assert sweep.run(spec, tmp_path / "a", resume=True, progress=False)["complete"]
    sweep.run(EXAMPLE, tmp_path / "b", progress=False)  # one chunk of 4
    np.testing.assert_array_equal(np.load(tmp_path / "a" / "policies.npy"), np.load(tmp_path / "b" / "policies.npy"))
    ta = pq.read_table(tmp_path / "a" / "results.parquet").to_pydict()
    tb = pq.read_table(tmp_path / "b" / "results.parquet").to_pydict()
    assert ta == tb
    # --resume where nothing was written yet (a sweep killed before spec.json) is a fresh run
    assert sweep.run(spec, tmp_path / "c", resume=True, progress=False)["complete"]
    np.testing.assert_array_equal(np.load(tmp_path / "c" / "policies.npy"), np.load(tmp_path / "b" / "policies.npy"))
    assert pq.read_table(tmp_path / "c" / "results.parquet").to_pydict() == tb
    (tmp_path / "a" / "chunks" / "g000_c000001.npz").write_bytes(b"garbage")
    with pytest.raises(Exception, match="g000_c000001.npz"):
        sweep.run(spec, tmp_path / "a", resume=True, progress=False)


# ------------------------------------------------------------------ independent NumPy reference (docs/model.md §1)

_BIT = {"FL": 7, "FC": 6, "FR": 5, "L": 4, "R": 3, "BL": 2, "BC": 1, "BR": 0}
MAINTAIN, ACCEL, BRAKE, LEFT, RIGHT = 0, 1, 2, 3, 4


def _np_model(n_lanes):
    """The expected-state model of docs/model.md §1 in plain NumPy: for every (lane, 8 neighbour bits, action) the
    masked bits, next lane, next bits (HV moves, TVs stay, newly exposed cells empty) and the accident flag."""
    lanes, bs, acts = np.meshgrid(np.arange(n_lanes), np.arange(256), np.arange(5), indexing="ij")
    fam = np.where(lanes == 0, 0, np.where(lanes == n_lanes - 1, 2, 1))
    keep_left = sum(1 << _BIT[k] for k in ("FC", "FR", "R", "BC", "BR"))  # cells beyond the edge do not exist
    keep_right = sum(1 << _BIT[k] for k in ("FL", "FC", "L", "BL", "BC"))
    b = np.where(fam == 0, bs & keep_left, np.where(fam == 2, bs & keep_right, bs))
    c = {k: (b >> v) & 1 for k, v in _BIT.items()}

    def pack(**cells):
        return sum(cells.get(k, 0) << v for k, v in _BIT.items())

    nxt = {ACCEL: pack(L=c["FL"], R=c["FR"], BL=c["L"], BR=c["R"]),  # window one row ahead, HV cell left empty
           BRAKE: pack(FL=c["L"], FR=c["R"], L=c["BL"], R=c["BR"]),
           LEFT: pack(FC=c["FL"], FR=c["FC"], BC=c["BL"], BR=c["BC"]),  # the old centre column is now on the right
           RIGHT: pack(FL=c["FC"], FC=c["FR"], BL=c["BC"], BC=c["BR"])}
    bn = np.select([acts == a for a in nxt], list(nxt.values()), b)
    ln = np.clip(lanes + (acts == RIGHT) - (acts == LEFT), 0, n_lanes - 1)
    bad = (((acts == ACCEL) & (c["FC"] == 1)) | ((acts == BRAKE) & (c["BC"] == 1))
           | ((acts == LEFT) & ((lanes == 0) | (c["L"] == 1)))
           | ((acts == RIGHT) & ((lanes == n_lanes - 1) | (c["R"] == 1))))
    return b, c, lanes, acts, ln, bn, bad


def _np_exact(w, gamma, n_lanes):
    """Exact Q (3, 320, 5), optimal sets and reachable states by NumPy value iteration (docs/model.md §1)."""
    b, c, lanes, acts, ln, bn, bad = _np_model(n_lanes)
    r = np.zeros((3, *b.shape))
    for k in range(3):  # features in Table III order: accelerate brake maintain left right HV-position overtake
        inner = {0: LEFT, 2: RIGHT}.get(k, -1)  # tailgate accident
        front_target = np.where(acts == LEFT, c["FL"], c["FR"])
        overtake = (k != 1) & (acts == inner) & ~bad & (front_target != c["FC"])
        phi = [acts == ACCEL, acts == BRAKE, acts == MAINTAIN, acts == LEFT, acts == RIGHT, lanes == 0, overtake,
               (c["FC"] == 1) & ~bad, bad]
        r[k] = sum(wf * f for wf, f in zip(w, phi))
    q = np.zeros_like(r)
    for _ in range(10_000):
        qn = r + gamma * np.where(bad, 0.0, q.max(-1)[:, ln, bn])  # same κ: the expected next observation
        done = np.max(np.abs(qn - q)) < 1e-15
        q = qn
        if done:
            break
    tol = 1e-9 * max(1.0, np.abs(q).max())
    opt = q >= q.max(-1, keepdims=True) - tol
    internal = list(range(1, n_lanes - 1))
    mid = internal[len(internal) // 2] if internal else 0
    q320, o320 = np.zeros((3, 320, 5)), np.zeros((3, 320, 5), bool)
    for bits in range(256):  # the state index table of docs/model.md §1
        x = {k: (bits >> v) & 1 for k, v in _BIT.items()}
        left = x["FC"] * 16 + x["FR"] * 8 + x["R"] * 4 + x["BC"] * 2 + x["BR"]
        right = 288 + x["FL"] * 16 + x["FC"] * 8 + x["L"] * 4 + x["BL"] * 2 + x["BC"]
        q320[:, left], o320[:, left] = q[:, 0, bits], opt[:, 0, bits]
        q320[:, right], o320[:, right] = q[:, n_lanes - 1, bits], opt[:, n_lanes - 1, bits]
        if internal:
            q320[:, 32 + bits] = q[:, mid, bits]
            o320[:, 32 + bits] = np.all(opt[:, internal, bits], axis=1)  # optimal in every internal lane
        else:
            o320[:, 32 + bits] = True
    reach = np.ones(320, bool)
    reach[32:288] = bool(internal)
    return q320, o320, reach


def test_resume_with_changed_spec_content_is_refused_naming_the_change(tmp_path, capsys):
    f = tmp_path / "s.json"
    f.write_text(json.dumps({**EXAMPLE, "chunk": 3}))
    assert cli.main(["sweep", str(f), "--out", str(tmp_path / "o"), "--no-figures"]) == 0
    before = sorted(p.name for p in (tmp_path / "o").rglob("*"))
    f.write_text(json.dumps({**EXAMPLE, "chunk": 3, "steps": 30, "axes": {**EXAMPLE["axes"], "alpha": [0.5]}}))
    capsys.readouterr()
    assert cli.main(["sweep", str(f), "--out", str(tmp_path / "o"), "--resume", "--no-figures"]) == 2
    err = capsys.readouterr().err
    assert "--resume" in err and "steps: stored 20, given 30" in err and "axes.alpha: stored [0.75], given [0.5]" in err
    assert "content hash" in err and "Traceback" not in err
    assert sorted(p.name for p in (tmp_path / "o").rglob("*")) == before  # nothing written


def test_batched_value_iteration_equals_numpy_value_iteration():
    # 4 rows: at 5 lanes the batch size of a 4-learner sweep chunk (one compiled program)
    ws = np.asarray([W1, W2, [0.1, -0.3, 0.05, -0.2, 0.1, 0.02, 0.3, -0.1, -1.0], W1])
    gs = np.asarray([0.5, 0.9, 0.2, 0.7])
    for n_lanes in (2, 3, 5):
        q, opt, reach = mdp.solve_batch(ws, gs, n_lanes)
        for i in range(4):
            rq, ropt, rreach = _np_exact(ws[i], gs[i], n_lanes)
            np.testing.assert_allclose(q[i][:, reach], rq[:, rreach], rtol=1e-9, atol=1e-10)
            np.testing.assert_array_equal(opt[i][:, reach], ropt[:, rreach])
            np.testing.assert_array_equal(reach, rreach)
        assert not np.array_equal(q[0], q[1])  # the rows are solved for their own weights and γ


def test_policy_agreement_by_hand():
    q = np.zeros((3, 320, 5), np.float32)  # greedy (first argmax) = maintain everywhere ...
    q[1, :5, ACCEL] = 1.0  # ... except accelerate at κ = 1, s < 5
    optimal = np.zeros((3, 320, 5), bool)
    optimal[:, :, BRAKE] = True
    optimal[0, :100, MAINTAIN] = True  # maintain optimal at κ = 0, s < 100: 100 entries
    optimal[1, :5, ACCEL] = True  # accelerate at κ = 1, s < 5: 5 entries
    visits = np.zeros((3, 320, 5), np.int32)
    visits[0, :10, 2] = 1  # κ = 0, s < 10 (10 states, all agreeing)
    visits[1, 3:8, 4] = 2  # κ = 1, s = 3..7 (5 states; 3 and 4 agree)
    visits[2, 300, 0] = 1  # κ = 2, s = 300 (disagrees)
    reachable = np.arange(320) < 288  # 3 × 288 = 864 reachable entries, every agreeing one among them
    counts = [int(x) for x in jax.jit(QL.policy_agreement)(q, visits, optimal, reachable)]
    assert counts == [10 + 2, 10 + 5 + 1, 100 + 5, 864]
    assert mdp.agreement_counts(q, visits, optimal, reachable) == (12, 16, 105, 864)


def test_traced_values_do_not_recompile():
    spec = sweep.load_spec(EXAMPLE)
    idx = np.arange(4)
    sweep.run_chunk(spec, (5, 32, "expected"), sweep.learner_configs(spec, idx))
    n = sweep.TRACES["train"]
    other = sweep.load_spec({**EXAMPLE, "axes": {"weights": [W2, W1], "alpha": [0.3], "gamma": [0.7],
                                                 "epsilon": [0.2], "tv_probs": [[1, 1, 1, 1, 1]],
                                                 "init_density": [0.1], "episode_len": [150], "seed": [3, 4]}})
    sweep.run_chunk(other, (5, 32, "expected"), sweep.learner_configs(other, idx))
    assert sweep.TRACES["train"] == n


@pytest.mark.parametrize("axes, word", [
    ({"speed": [1]}, "unknown axis"),
    ({"alpha": []}, "axes.alpha"),
    ({"alpha": {"grid": [0.9, 0.1], "num": 3}}, "axes.alpha"),
    ({"weights": [["a", 0, 0, 0, 0, 0, 0, 0, 0]]}, "weights.accelerate"),
    ({"gamma": [0.5, 1.0]}, "gamma"),
    ({"seed": {"range": [0, 200]}, "alpha": {"grid": [0.1, 1], "num": 600}}, "max_learners"),
    ({"mix": {"styles": ["overtaking", "tailgating"], "values": [1.5]}}, "axes.mix"),
])
def test_bad_specs_are_clear_errors_before_work(tmp_path, capsys, axes, word):
    (tmp_path / "s.json").write_text(json.dumps({**EXAMPLE, "axes": axes}))
    assert cli.main(["sweep", str(tmp_path / "s.json"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert word in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_unwritable_out_and_bad_files(tmp_path, capsys):
    (tmp_path / "s.json").write_text(json.dumps(EXAMPLE))
    (tmp_path / "file").write_text("x")
    assert cli.main(["sweep", str(tmp_path / "s.json"), "--out", str(tmp_path / "file" / "o")]) == 2
    assert cli.main(["sweep", str(tmp_path / "s.json"), "--out", ""]) == 2
    (tmp_path / "bad.toml").write_text("steps = = 3")
    assert cli.main(["sweep", str(tmp_path / "bad.toml"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "--out" in err and "bad.toml" in err and "Traceback" not in err


_CHILD = """
import json, sys
import jax
import numpy as np
from jaxdrive.workflows import sweep
assert jax.local_device_count() == 2
spec = json.loads(sys.argv[1])
s = sweep.run(spec, sys.argv[2], progress=False)
print(json.dumps({"devices": s["devices"]}))
"""


@pytest.mark.slow
def test_two_host_devices_give_the_same_rows(tmp_path):
    spec = {**EXAMPLE, "axes": {"weights": [W1, W2], "seed": [0, 1, 2]}}
    sweep.run(spec, tmp_path / "one", progress=False)
    env = {**os.environ, "XLA_FLAGS": os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"}
    p = subprocess.run([sys.executable, "-c", _CHILD, json.dumps(spec), str(tmp_path / "two")], env=env,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    assert json.loads(p.stdout.strip().splitlines()[-1])["devices"] == 2
    np.testing.assert_array_equal(np.load(tmp_path / "one" / "policies.npy"),
                                  np.load(tmp_path / "two" / "policies.npy"))
    assert (pq.read_table(tmp_path / "one" / "results.parquet").to_pydict()
            == pq.read_table(tmp_path / "two" / "results.parquet").to_pydict())


_MESH_CHILD = """
import importlib, json, sys
import numpy as np
from jaxdrive.workflows import sweep
sweep_run = importlib.import_module("jaxdrive.workflows.sweep.run")  # the module (the package exports run())
spec = sweep.load_spec(json.loads(sys.argv[1]))
static = (5, 32, "expected")
fn = sweep_run.chunk_program(spec, static, sweep.local_mesh())
args = sweep_run.prepare_chunk(spec, static, sweep.learner_configs(spec, np.arange(2)))
fn.precompile(*args, n_points=len(spec.curve_steps))
after_precompile = sweep.TRACES["train"]
rows = len(fn(*args)["policy"])
print(json.dumps({"after_precompile": after_precompile, "traces": sweep.TRACES["train"],
                  "executables": fn.cache_size(), "rows": rows}))
"""


@pytest.mark.slow
def test_mesh_chunk_program_compiles_in_precompile(tmp_path):
    """Over two host devices the chunk's two programs (training, evaluation) are traced and compiled by
    ``precompile`` (``time_split`` books it as compile) and the chunk's call reuses those executables."""
    env = {**os.environ, "XLA_FLAGS": os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"}
    p = subprocess.run([sys.executable, "-c", _MESH_CHILD, json.dumps(EXAMPLE)], env=env, capture_output=True,
                       text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    assert json.loads(p.stdout.strip().splitlines()[-1]) == {"after_precompile": 2, "traces": 2, "executables": 2,
                                                            "rows": 2}


@pytest.mark.slow
def test_sigkill_at_random_moments_then_resume_equals_an_uninterrupted_run(tmp_path):
    """SIGKILL `jaxdrive sweep` before anything is written, after the first chunk file, and at a random moment,
    resuming each time; the finished folder equals an uninterrupted run's bit for bit."""
    spec = tmp_path / "s.json"
    spec.write_text(json.dumps({**EXAMPLE, "chunk": 1}))  # 4 chunks
    env = cli_env(tmp_path / "xla")
    run_cli(["sweep", str(spec), "--out", str(tmp_path / "ref"), "--no-figures"], env)
    out = tmp_path / "k"
    argv = ["sweep", str(spec), "--out", str(out), "--no-figures", "--resume"]
    chunks = lambda: len(list((out / "chunks").glob("*.npz"))) if (out / "chunks").exists() else 0
    rng = np.random.default_rng(0)
    killed = [kill_when(argv, env, lambda: True, delay=float(rng.uniform(0.0, 0.5))),  # while importing
              kill_when(argv, env, lambda: chunks() >= 1),
              kill_when(argv, env, lambda: chunks() >= 2, delay=float(rng.uniform(0.0, 2.0)))]
    assert killed[0]  # JAX alone takes longer to import than the delay
    run_cli(argv, env)
    for name in ("results.parquet", "results.csv", "curves.parquet", "curves.csv", "policies.npy"):
        assert (out / name).read_bytes() == (tmp_path / "ref" / name).read_bytes(), name


@pytest.mark.slow
def test_closed_loop_column_follows_the_policy():
    pol = np.stack([np.full((3, 320), T.MAINTAIN), np.full((3, 320), T.LEFT), np.full((3, 320), -1)])
    q = CL.policy_q(pol)
    assert (np.argmax(q, -1) == np.maximum(pol, 0)).all()  # -1 (never visited) drives as maintain
    cols = CL.closed_loop_columns(pol, {"n_lanes": np.full(3, 5)}, {"scenes": 2, "duration": 8.0, "seed": 0})
    assert cols["cl_lane_changes"][0] == 0 and cols["cl_lane_changes"][2] == 0
    assert cols["cl_lane_changes"][1] + cols["cl_unsafe_vetoed"][1] > 0  # always-left changes lane or is vetoed
    assert cols["cl_mean_speed"][0] == cols["cl_mean_speed"][2] > 0


def test_greedy_return_closed_form():
    """Always-maintain policy (never unsafe) with reward 1 per maintain: return = episode length exactly;
    an always-accelerate policy with reward = accident weight counts the accidents (≤ 1 per episode)."""
    seeds = jnp.arange(1, 9, dtype=jnp.uint32)
    ret = jax.jit(QL.greedy_return, static_argnums=(3, 4))  # one compile for the three checks
    w = np.zeros(9)
    w[2] = 1.0  # maintain
    p = mdp.make_params(w, episode_len=7)
    q = jnp.asarray(np.eye(5, dtype=np.float32)[np.full((3, 320), T.MAINTAIN)])
    np.testing.assert_array_equal(np.asarray(ret(q, p, seeds, 20, 5)), 7.0)
    p30 = mdp.make_params(w, episode_len=30)
    np.testing.assert_array_equal(np.asarray(ret(q, p30, seeds, 20, 5)), 20.0)  # n_steps bound
    w = np.zeros(9)
    w[8] = -1.0  # accident
    p = mdp.make_params(w, episode_len=50, init_density=1.0)  # full window: accelerating into FC is unsafe
    q = jnp.asarray(np.eye(5, dtype=np.float32)[np.full((3, 320), T.ACCELERATE)])
    np.testing.assert_array_equal(np.asarray(ret(q, p, seeds, 20, 5)), -1.0)
