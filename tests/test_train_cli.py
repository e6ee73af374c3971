"""train/solve CLI and checkpoint/resume (docs/model.md §1)."""

import json

import numpy as np
import pytest

from jaxdrive import cli, mdp
from jaxdrive.errors import UsageError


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
    kw = dict(style="tailgating", steps=20, envs=16, seed=3, progress=False, evaluate_policy=False, chunk=10)
    (tmp_path / "killed").mkdir()  # a run killed before it wrote anything
    b = mdp.train(out=tmp_path / "killed", resume=True, **kw)
    c = mdp.train(out=tmp_path / "c", **kw)
    np.testing.assert_array_equal(b.q, c.q)
    np.testing.assert_array_equal(b.visits, c.visits)
    assert b.transitions == c.transitions == 20 * 16
    assert (tmp_path / "killed" / "checkpoint.npz").is_file()
    assert cli.main(["train", "--resume", "--steps", "10", "--envs", "8", "--out", str(tmp_path / "none")]) == 0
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
    base = ["train", "--steps", "10", "--envs", "8", "--chunk", "5", "--out", str(out)]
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
        assert flag.lstrip("-").replace("-", "_") in err and "Traceback" not in err, (flag, err)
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
