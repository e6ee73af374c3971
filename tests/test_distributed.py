"""Multi-process runs: 2 processes over 127.0.0.1 (gloo CPU collectives) vs one process."""

import argparse
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from dist_helpers import ENV, assert_tables_equal, flags, launch, parts, table

from jaxdrive import distributed
from jaxdrive.errors import ParameterError, UsageError

# ------------------------------------------------------------------------------------------- flags

def ns(**kw):
    return argparse.Namespace(**{"coordinator": None, "num_processes": None, "process_id": None, **kw})


def test_flags_all_or_none_and_ranges():
    assert distributed.check_args(ns()) is None
    assert distributed.check_args(ns(coordinator="10.0.0.1:1234", num_processes=4, process_id=3)) == {
        "coordinator_address": "10.0.0.1:1234", "num_processes": 4, "process_id": 3}
    with pytest.raises(UsageError, match="all three"):
        distributed.check_args(ns(coordinator="h:1"))
    for bad, name in ((dict(coordinator="host", num_processes=2, process_id=0), "--coordinator"),
                      (dict(coordinator="h:0", num_processes=2, process_id=0), "--coordinator"),
                      (dict(coordinator="h:70000", num_processes=2, process_id=0), "--coordinator"),
                      (dict(coordinator="", num_processes=2, process_id=0), "--coordinator"),
                      (dict(coordinator="h:1", num_processes=0, process_id=0), "--num-processes"),
                      (dict(coordinator="h:1", num_processes=4097, process_id=0), "--num-processes"),
                      (dict(coordinator="h:1", num_processes=2, process_id=2), "--process-id"),
                      (dict(coordinator="h:1", num_processes=2, process_id=-1), "--process-id")):
        with pytest.raises(ParameterError) as e:
            distributed.check_args(ns(**bad))
        assert e.value.name == name


def test_cluster_detection_reads_slurm_and_jax_variables(monkeypatch):
    for k in list(os.environ):
        if k.startswith(("SLURM_", "OMPI_", "JAX_COORDINATOR")):
            monkeypatch.delenv(k)
    assert not distributed.cluster_in_environment()
    slurm = {"SLURM_JOB_ID": "7", "SLURM_STEP_NODELIST": "n[1-2]", "SLURM_NTASKS": "1", "SLURM_PROCID": "0",
             "SLURM_LOCALID": "0"}
    for k, v in slurm.items():
        monkeypatch.setenv(k, v)
    assert not distributed.cluster_in_environment()  # one task: no cluster, no initialize
    monkeypatch.setenv("SLURM_NTASKS", "2")
    assert distributed.cluster_in_environment()
    for k in slurm:
        monkeypatch.delenv(k)
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "h:1234")
    assert distributed.cluster_in_environment()


def test_bad_flags_exit_2_before_work(tmp_path):
    r = subprocess.run([sys.executable, "-m", "jaxdrive.cli", "sweep", str(tmp_path / "none.json"), "--out",
                        str(tmp_path / "o"), "--coordinator", "127.0.0.1:1", "--num-processes", "2"],
                       capture_output=True, text=True, env=ENV, timeout=600)
    assert r.returncode == 2 and "--process-id" in r.stderr
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------------------------------- sweep

@pytest.mark.slow  # make test-all
def test_sweep_two_processes_bit_identical(tmp_path):
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"style": "overtaking", "steps": 50, "envs": 64, "chunk": 2, "eval_episodes": 4,
                                "axes": {"alpha": [0.5, 0.75], "seed": [0, 1]}}))
    outs = {}
    for n in (1, 2):
        d = tmp_path / f"p{n}"
        res = launch(lambda i, port, n=n, d=d: [sys.executable, "-m", "jaxdrive.cli", "sweep", str(spec), "--out",
                                                str(d), "--no-figures", "--json", *flags(i, port, n)], n)
        outs[n] = (d, res)
    (d1, _), (d2, r2) = outs[1], outs[2]
    for name in ("results", "curves"):
        assert_tables_equal(d1 / f"{name}.parquet", d2 / f"{name}.parquet")
    assert np.array_equal(np.load(d1 / "policies.npy"), np.load(d2 / "policies.npy"))
    assert sorted(p.name for p in (d2 / "chunks").iterdir()) == ["g000_c000000.npz", "g000_c000001.npz"]
    s2 = json.loads(r2[0][1].strip().splitlines()[-1])
    assert s2["processes"] == 2 and s2["n_learners"] == 4 and s2["complete"]
    assert r2[1][1] == ""  # process 1 prints nothing on stdout
    # a learner's row is its own: chunk 1 (learners 2, 3) written by process 1 holds seed 0/1 at alpha 0.75
    res = table(d2 / "results.parquet")
    assert res["alpha"] == [0.5, 0.5, 0.75, 0.75] and res["seed"] == [0, 1, 0, 1]


# ------------------------------------------------------------------------------------------ safety

SAFETY = """
import argparse, json, sys
from pathlib import Path
from jaxdrive import distributed
from jaxdrive.workflows import safety
from jaxdrive.scenarios import dist as sd
out, n, i, port = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
if n > 1:
    distributed.initialize(argparse.Namespace(coordinator="127.0.0.1:" + port, num_processes=n, process_id=i))
dist = sd.from_dict({"name": "synthetic", "parameters": {
    "cutin_gap": {"dist": "uniform", "low": 1, "high": 80},
    "cutin_rel_speed": {"dist": "uniform", "low": -20, "high": 10},
    "event": {"dist": "categorical", "values": ["none", "cut_in"], "probs": [0.7, 0.3]}}})
runs = {"naive": dict(scenes=1000, chunk=250),
        "importance": dict(scenes=1000, chunk=250, method="importance", ce_rounds=2, ce_scenes=500),
        "halfwidth": dict(rel_halfwidth=0.3, chunk=100, max_scenes=5000)}
doc = {}
for mode, kw in runs.items():
    res = safety.run(dist, out / mode, runner=safety.SyntheticRunner(0.5), progress=False, report=False,
                              **kw)
    doc[mode] = {k: res[k] for k in ("scenes", "collisions", "collision_seeds", "collision_probability",
                                     "total_scenes")}
mtimes = lambda: {str(p): p.stat().st_mtime_ns for p in sorted((out / "naive").rglob("*.parquet"))}
before = mtimes()
distributed.sync_processes("test-resume")
res = safety.run(dist, out / "naive", runner=safety.SyntheticRunner(0.5), progress=False, report=False,
                          resume=True, **runs["naive"])
doc["resumed"] = {k: res[k] for k in doc["naive"]}
doc["recomputed"] = before != mtimes()
if distributed.is_writer():
    print(json.dumps(doc))
"""


def run_safety(out, n):
    res = launch(lambda i, port: [sys.executable, "-c", SAFETY, str(out), str(n), str(i), str(port)], n)
    assert res[1:] == [(0, "", r[2]) for r in res[1:]]  # only process 0 prints on stdout
    return json.loads(res[0][1].strip().splitlines()[-1])



@pytest.mark.slow  # make test-all: 2-process bit identity: test-all with the sweep and train ones
def test_safety_two_processes_bit_identical(tmp_path):
    """naive, importance (2 CE rounds) and the --rel-halfwidth stop rule; then --resume of the whole run."""
    one, two = run_safety(tmp_path / "one", 1), run_safety(tmp_path / "two", 2)
    assert two == one
    assert one["resumed"] == one["naive"] and not one["recomputed"]
    for mode in ("naive", "importance", "halfwidth"):
        a, b = tmp_path / "one" / mode, tmp_path / "two" / mode
        assert one[mode]["collisions"] > 0 and len(one[mode]["collision_seeds"]) == one[mode]["collisions"]
        p1, p2 = parts(a), parts(b)
        assert set(p1) <= set(p2) and len(p2) - len(p1) <= 1  # the stop rule's block may add N-1 chunks
        for p in p1:
            assert_tables_equal(a / p, b / p)
        r = json.loads((b / "result.json").read_text())
        assert r["processes"] == 2 and r["collisions"] == one[mode]["collisions"]
        # independent count: collisions = main-part rows with o_collision, read from the Parquet files
        k = sum(int(np.sum(table(a / p)["o_collision"])) for p in p1 if p.parts[1] == "main")
        assert k == one[mode]["collisions"]


# ------------------------------------------------------------------------------------------- train

@pytest.mark.slow  # make test-all
def test_train_two_processes_split_rollouts_bit_identical(tmp_path):
    """One learner, its rollouts split over 2 processes (all-gathered updates): q.npz and the counts equal a
    single-process run bit for bit, and a --resume from the 2-process checkpoint finishes the same run. Steps are
    whole --chunk multiples (50, then 100): one compiled chunk per process instead of a second for a remainder."""
    outs = {}
    for n in (1, 2):
        d = tmp_path / f"p{n}"
        res = launch(lambda i, port, n=n, d=d: [sys.executable, "-m", "jaxdrive.cli", "train", "--steps", "50",
                                                "--envs", "64", "--chunk", "25", "--lanes", "4", "--out", str(d),
                                                "--json", *flags(i, port, n)], n)
        outs[n] = (d, res)
    (d1, r1), (d2, r2) = outs[1], outs[2]
    a, b = np.load(d1 / "q.npz"), np.load(d2 / "q.npz")
    assert np.array_equal(a["q"], b["q"]) and np.array_equal(a["visits"], b["visits"])
    m1, m2 = (json.loads(r[0][1].strip().splitlines()[-1]) for r in (r1, r2))
    assert (m1["transitions"], m1["episodes"]) == (m2["transitions"], m2["episodes"]) == (50 * 64, m1["episodes"])
    assert m1["policy"] == m2["policy"]
    assert (m1["processes"], m1["devices"], m2["processes"], m2["devices"]) == (1, 1, 2, 2)
    assert r2[1][1] == ""  # process 1 prints nothing on stdout
    c1, c2 = np.load(d1 / "checkpoint.npz"), np.load(d2 / "checkpoint.npz")
    assert all(np.array_equal(c1[k], c2[k]) for k in c1.files)  # the gathered state, whole
    # resume the 2-process run for 50 more steps with 2 processes, and the 1-process run with 1: still equal
    for n, d in ((1, d1), (2, d2)):
        launch(lambda i, port, n=n, d=d: [sys.executable, "-m", "jaxdrive.cli", "train", "--steps", "100",
                                          "--envs", "64", "--chunk", "25", "--lanes", "4", "--out", str(d),
                                          "--resume", "--json", *flags(i, port, n)], n)
    a, b = np.load(d1 / "q.npz"), np.load(d2 / "q.npz")
    assert np.array_equal(a["q"], b["q"]) and np.array_equal(a["visits"], b["visits"])
    assert int(a["visits"].sum()) == 100 * 64
