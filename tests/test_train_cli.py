"""train/solve CLI and checkpoint/resume (SPEC §1)."""

import json

import numpy as np

from jaxdrive import cli, mdp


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
    assert cli.main(["train", "--resume", "--out", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err
    assert "steps" in err and "Traceback" not in err
