"""train/solve CLI and checkpoint/resume (docs/model.md §1)."""

import json
import os
import signal
import subprocess
import sys
import time
import zipfile

import numpy as np
import pytest

from jaxdrive import cli, mdp
from jaxdrive.errors import UsageError


# every run here: 32 rollouts in chunks of 10 steps (one compiled chunk program for the file)
def test_resume_equals_uninterrupted(tmp_path):
    kw = dict(style="tailgating", steps=40, envs=32, seed=5, progress=False, evaluate_policy=False)
    a = mdp.train(out=tmp_path / "a", chunk=10, max_chunks=2, **kw)  # interrupted after 20 steps
    assert a.metrics["steps_done"] == 20
    b = mdp.train(out=tmp_path / "a", chunk=10, resume=True, **kw)
    c = mdp.train(out=tmp_path / "c", chunk=10, **kw)  # uninterrupted
    np.testing.assert_array_equal(b.q, c.q)
    np.testing.assert_array_equal(b.visits, c.visits)
    assert b.episodes == c.episodes and b.transitions == c.transitions == 40 * 32
    np.testing.assert_array_equal(mdp.load_policy(tmp_path / "a"), c.q)


def test_resume_before_the_first_checkpoint_is_a_fresh_run(tmp_path, capsys):
    kw = dict(style="tailgating", steps=20, envs=32, seed=3, progress=False, evaluate_policy=False, chunk=10)
    (tmp_path / "killed").mkdir()  # a run killed before it wrote anything
    b = mdp.train(out=tmp_path / "killed", resume=True, **kw)
    c = mdp.train(out=tmp_path / "c", **kw)
    np.testing.assert_array_equal(b.q, c.q)
    np.testing.assert_array_equal(b.visits, c.visits)
    assert b.transitions == c.transitions == 20 * 32
    assert (tmp_path / "killed" / "checkpoint.npz").is_file()
    assert cli.main(["train", "--resume", "--steps", "10", "--envs", "32", "--chunk", "10", "--out",
                     str(tmp_path / "none")]) == 0
    assert "starting the run afresh" in capsys.readouterr().err


def test_train_cli_json(tmp_path, capsys):
    out = tmp_path / "run"
    rc = cli.main(["train", "--style", "overtaking", "--steps", "20", "--envs", "32", "--chunk", "10",
                   "--out", str(out), "--json"])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    for k in ("transitions", "episodes", "wall_seconds", "behaviour_failures", "agreement_with_exact", "policy"):
        assert k in doc
    assert doc["transitions"] == 640
    assert np.asarray(doc["policy"]).shape == (3, 320)
    assert set(doc["behaviour_failures"]) == {f"O{i}" for i in range(1, 8)} | {f"T{i}" for i in range(1, 8)}
    for f in ("q.npz", "config.json", "metrics.json", "checkpoint.npz"):
        assert (out / f).exists()
    assert mdp.load_policy(out).shape == (3, 320, 5)


def test_solve_cli_json_and_weights_file(tmp_path, capsys):
    wf = tmp_path / "w.json"
    wf.write_text(json.dumps({"tailgate": 0.225, "accelerate": 0.05, "brake": -0.5, "left_turn": -0.025,
                              "right_turn": -0.025, "overtake": 0.025}))
    assert cli.main(["solve", "--style", "tailgating", "--weights", str(wf), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["weights"] == list(mdp.STYLES["tailgating"])
    assert all(doc["behaviour_failures"][f"T{i}"] == 0 for i in range(1, 8))


def test_bad_input_exit_2(tmp_path, capsys):
    assert cli.main(["train", "--steps", "0", "--out", str(tmp_path / "x")]) == 2
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert cli.main(["solve", "--weights", str(bad)]) == 2
    assert cli.main(["solve", "--lanes", "9"]) == 2
    err = capsys.readouterr().err
    assert "steps" in err and "Traceback" not in err


def test_damaged_run_folder_and_bad_numbers_exit_2(tmp_path, capsys):
    out = tmp_path / "run"
    base = ["train", "--steps", "10", "--envs", "32", "--chunk", "10", "--out", str(out)]
    assert cli.main(base) == 0
    capsys.readouterr()
    cfg_text = (out / "config.json").read_text()
    good = (out / "checkpoint.npz").read_bytes()
    with np.load(out / "checkpoint.npz") as d:
        arrays = {k: d[k] for k in d.files}
    damaged = {"random": np.random.default_rng(0).bytes(500), "truncated": good[: len(good) // 2]}
    for name, data in damaged.items():
        (out / "checkpoint.npz").write_bytes(data)
        assert cli.main(base + ["--resume", "--steps", "20"]) == 2, name
        assert "checkpoint.npz" in capsys.readouterr().err
    np.savez(out / "checkpoint.npz", **{k: v for k, v in arrays.items() if k != "seeds"})
    assert cli.main(base + ["--resume"]) == 2
    assert "seeds" in capsys.readouterr().err
    assert (out / "config.json").read_text() == cfg_text  # a failed resume never rewrites config.json
    (out / "checkpoint.npz").write_bytes(good)
    (out / "config.json").write_text("{broken")
    assert cli.main(base + ["--resume"]) == 2
    assert "config.json" in capsys.readouterr().err
    (out / "config.json").unlink()
    assert cli.main(base + ["--resume"]) == 2
    assert "config.json" in capsys.readouterr().err
    for flag, value in (("--seed", str(10**30)), ("--envs", str(10**30)), ("--steps", str(10**30)),
                        ("--steps", "100000000"), ("--alpha", "0"), ("--gamma", "1"), ("--epsilon", "nan"),
                        ("--episode-len", "0")):
        args = ["train", "--out", str(tmp_path / "x"), flag, value]
        assert cli.main(args) == 2, (flag, value)
        err = capsys.readouterr().err
        assert f"error: {flag}: " in err and "Traceback" not in err, (flag, err)  # named as typed
    assert cli.main(["train", "--out", ""]) == 2
    assert "--out" in capsys.readouterr().err
    for w in (["0.1"] * 9, [1e308] * 9, [0.1] * 8):
        (tmp_path / "w.json").write_text(json.dumps(w))
        assert cli.main(["train", "--weights", str(tmp_path / "w.json"), "--out", str(tmp_path / "y")]) == 2
        assert "weights" in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_load_policy_refuses_nan_and_strings(tmp_path):
    q = np.zeros((3, 320, 5), np.float32)
    q[1, 2, 3] = np.nan
    np.save(tmp_path / "nan.npy", q)
    np.save(tmp_path / "str.npy", np.full((3, 320, 5), "a"))
    for f in ("nan.npy", "str.npy"):
        with pytest.raises(UsageError, match=f):
            mdp.load_policy(tmp_path / f)
    with pytest.raises(UsageError):
        mdp.load_policy("")


def test_resume_with_a_changed_argument_is_refused_naming_stored_and_given(tmp_path, capsys):
    out = tmp_path / "run"
    base = ["train", "--style", "tailgating", "--steps", "10", "--envs", "32", "--chunk", "10", "--seed", "3",
            "--alpha", "0.5", "--out", str(out)]
    assert cli.main(base) == 0
    capsys.readouterr()
    cfg = (out / "config.json").read_text()
    ckpt = (out / "checkpoint.npz").read_bytes()
    changes = [(["--seed", "4"], "--seed: stored 3, given 4"), (["--envs", "16"], "--envs: stored 32, given 16"),
               (["--style", "overtaking"], '--style: stored "tailgating", given "overtaking"'),
               (["--lanes", "4"], "--lanes: stored 5, given 4"),
               (["--alpha", "0.25"], "--alpha: stored 0.5, given 0.25"),
               (["--gamma", "0.6"], "--gamma: stored (absent), given 0.6"),
               (["--bootstrap", "sampled"], '--bootstrap: stored "expected", given "sampled"')]
    for extra, message in changes:
        assert cli.main(base + extra + ["--resume", "--steps", "20"]) == 2, extra
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, (extra, err)
    wf = tmp_path / "w.json"  # the weights are stored by value: another file with other numbers is refused
    w = list(mdp.STYLES["tailgating"])
    w[0] += 0.01
    wf.write_text(json.dumps(w))
    assert cli.main(base + ["--weights", str(wf), "--resume"]) == 2
    assert "--weights: stored [" in capsys.readouterr().err
    wf.write_text(json.dumps(list(mdp.STYLES["tailgating"])))  # same numbers from a file: the same run
    assert (out / "config.json").read_text() == cfg and (out / "checkpoint.npz").read_bytes() == ckpt
    assert cli.main(base + ["--weights", str(wf), "--resume", "--steps", "20"]) == 0
    assert json.loads((out / "metrics.json").read_text())["steps_done"] == 20


def _checkpoint_step(path):
    try:
        with np.load(path) as d:
            return int(d["step"])
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):  # not there yet
        return -1


@pytest.mark.slow
def test_train_sigkilled_at_random_moments_then_resumed_equals_an_uninterrupted_run(tmp_path):
    """`jaxdrive train` SIGKILLed before its first checkpoint and after random numbers of chunks, each time
    resumed with --resume: the final q.npz, metrics (but wall time) and checkpoint equal an uninterrupted run's."""
    steps, chunk = 600, 10
    args = ["train", "--style", "tailgating", "--steps", str(steps), "--envs", "256", "--chunk", str(chunk),
            "--seed", "11", "--json"]
    env = {**os.environ, "JAXDRIVE_COMPILATION_CACHE": str(tmp_path / "xla")}  # compiled once, for every child
    cmd = [sys.executable, "-m", "jaxdrive.cli"]
    ref = subprocess.run(cmd + args + ["--out", str(tmp_path / "ref")], env=env, capture_output=True, text=True,
                         timeout=1800)
    assert ref.returncode == 0, ref.stderr
    out = tmp_path / "killed"
    rng = np.random.default_rng(0)
    targets = [None] + sorted(int(x) for x in rng.integers(1, steps // chunk, 3) * chunk)
    seen = []
    for target in targets:
        proc = subprocess.Popen(cmd + args + ["--out", str(out), "--resume"], env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 1800  # a generous bound on one child, not a timing assertion
        while proc.poll() is None and time.monotonic() < deadline:
            step = _checkpoint_step(out / "checkpoint.npz")
            if (step >= target) if target is not None else (out / "config.json").exists():
                break
            time.sleep(0.001)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=600)
        seen.append((target, proc.returncode, _checkpoint_step(out / "checkpoint.npz")))
    # seen[0]: killed once config.json was written, nearly always before the first checkpoint (during the compile)
    assert any(rc == -signal.SIGKILL and 0 < step < steps for _, rc, step in seen), seen  # killed mid-run
    last = subprocess.run(cmd + args + ["--out", str(out), "--resume"], env=env, capture_output=True, text=True,
                          timeout=1800)
    assert last.returncode == 0, last.stderr
    a, b = json.loads(ref.stdout.splitlines()[-1]), json.loads(last.stdout.splitlines()[-1])
    assert {k: v for k, v in a.items() if k != "wall_seconds"} == {k: v for k, v in b.items() if k != "wall_seconds"}
    for name in ("q.npz", "checkpoint.npz"):
        with np.load(tmp_path / "ref" / name) as x, np.load(out / name) as y:
            assert sorted(x.files) == sorted(y.files)
            for k in x.files:
                np.testing.assert_array_equal(x[k], y[k], err_msg=f"{name}:{k}")
    assert (tmp_path / "ref" / "config.json").read_text() == (out / "config.json").read_text()
