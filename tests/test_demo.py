"""Demo step registry: installed step functions, appended steps, --resume on good/corrupt results, flags."""

import json

import pytest

from jaxdrive.errors import ParameterError
from jaxdrive.workflows import demo
from jaxdrive.workflows.demo import steps


@pytest.fixture
def registry(monkeypatch):
    monkeypatch.setattr(steps, "STEPS", list(steps.STEPS))
    calls = []

    def toy(out_dir, quick):
        calls.append(quick)
        return {"value": 41 + len(calls)}

    demo.register(demo.Step("toy", "A toy step", toy, lambda res: [f"value = {res['value']}", ""]))
    return calls


def test_every_registered_step_is_an_installed_function():
    import jaxdrive

    root = jaxdrive.__file__.rsplit("/", 1)[0]
    for step in demo.STEPS:
        fn = demo.resolve(step.run)
        assert callable(fn) and fn.__module__.startswith("jaxdrive."), step.name
        assert __import__(fn.__module__, fromlist=["_"]).__file__.startswith(root)  # not experiments/
        assert step.render is None or callable(demo.resolve(step.render))


def test_appended_step_runs_and_renders(tmp_path, registry):
    res = demo.run(tmp_path, quick=True, only=["toy"])
    assert registry == [True]
    assert json.loads((tmp_path / "toy" / "result.json").read_text()) == {"value": 42}
    report = (tmp_path / "REPORT.md").read_text()
    assert "## A toy step" in report and "value = 42" in report and res["results"] == {"toy": {"value": 42}}
    with pytest.raises(ParameterError):
        demo.register(demo.Step("toy", "again", lambda o, q: {}))
    with pytest.raises(ParameterError):
        demo.select(["nope"])


def test_resume_skips_good_and_reruns_corrupt(tmp_path, registry, capsys):
    demo.run(tmp_path, only=["toy"])
    demo.run(tmp_path, only=["toy"], resume=True)
    assert len(registry) == 1  # skipped
    for bad in ("", "{not json", "[1, 2]"):
        (tmp_path / "toy" / "result.json").write_text(bad)
        n = len(registry)
        demo.run(tmp_path, only=["toy"], resume=True)
        assert len(registry) == n + 1
        assert "result.json" in capsys.readouterr().err
        assert json.loads((tmp_path / "toy" / "result.json").read_text())["value"] == 42 + n


def test_cli_flags(tmp_path, capsys):
    from jaxdrive.cli import main

    f = tmp_path / "file"
    f.write_text("x")
    for flags in (["--out", ""], ["--out", str(f)], ["--out", "/proc/demo"], ["--only", "nope"]):
        with pytest.raises(SystemExit) if flags[0] == "--only" else _noraise():
            assert main(["demo", *flags]) == 2, flags
        capsys.readouterr()
    (tmp_path / "o" / "paths" / "result.json").mkdir(parents=True)
    assert main(["demo", "--out", str(tmp_path / "o"), "--only", "paths", "--resume"]) == 2
    assert "result.json" in capsys.readouterr().err


class _noraise:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False
