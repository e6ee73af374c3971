"""`jaxdrive plan` through jaxdrive.cli.main: JSON fields against independent checks, errors without traceback."""

import json
import math

import pytest

from jaxdrive.cli import main


def run_json(capsys, *argv):
    assert main(["plan", *argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_plan_quartic_json(capsys):
    out = run_json(capsys, "--algorithm", "quartic", "--width", "4", "--kappa-max", "0.15", "--side", "right")
    assert out["max_curvature"] == pytest.approx(0.15, rel=1e-4)
    assert out["lateral_offset"] == pytest.approx(-4.0, abs=1e-4)
    assert abs(out["start_heading_error_deg"]) < 1e-2 and abs(out["end_heading_error_deg"]) < 1e-2
    K = math.sqrt((math.sqrt(1 + 256 / (4 * 0.15) ** 2) - 1) / 2)  # docs/model.md §4 corrected Algorithm 2
    p = out["parameters"]
    assert p["K"] == pytest.approx(K, rel=1e-5) and out["longitudinal_length"] == pytest.approx(4 * K, rel=1e-4)
    for key in ("L", "d", "ell", "theta"):
        assert key in p
    assert out["arc_length"] > math.hypot(4.0, out["longitudinal_length"])


def test_plan_paper_variant_heading_error(capsys):
    out = run_json(capsys, "--variant", "paper", "--kappa-max", "0.25")
    assert abs(out["end_heading_error_deg"]) == pytest.approx(5.35, abs=0.01)
    assert out["lateral_offset"] == pytest.approx(4.0, abs=1e-4)


def test_plan_quadratic_json_and_plot(capsys, tmp_path):
    png = tmp_path / "p.png"
    out = run_json(capsys, "--algorithm", "quadratic", "--kappa-max", "0.2", "--plot", str(png))
    assert out["max_curvature"] == pytest.approx(0.2, rel=1e-4)
    assert out["lateral_offset"] == pytest.approx(4.0, abs=1e-4)
    p = out["parameters"]
    assert out["longitudinal_length"] == pytest.approx(2 * p["L"], rel=1e-5)
    assert p["L"] == pytest.approx(4.0 / (2 * math.tan(p["phi"])), rel=1e-5)  # L = W/(2 tan φ)
    assert png.stat().st_size > 1000


def test_plan_human_output(capsys):
    assert main(["plan", "--kappa-max", "0.1"]) == 0
    text = capsys.readouterr().out
    assert "Algorithm 2" in text and "max |curvature|" in text and "lateral offset: +4.0000 m" in text


@pytest.mark.parametrize("argv,name", [
    (["--kappa-max", "0"], "kappa_max"), (["--kappa-max", "-1"], "kappa_max"), (["--width", "0"], "width"),
    (["--width", "nan"], "width"), (["--kappa-max", "nan"], "kappa_max"),
    (["--algorithm", "quadratic", "--kappa-max", "3"], "kappa_max"),
    (["--width", "1e30"], "width"), (["--width", "1e-30"], "width"), (["--width", "-4"], "width"),
    (["--kappa-max", "1e30"], "kappa_max"), (["--kappa-max", "1e-30"], "kappa_max"),
    (["--n", str(10**30)], "n"), (["--n", "4"], "n"), (["--start", "0", "0", "1e30"], "start"),
    (["--start", "nan", "0", "0"], "start"), (["--start", "1e30", "0", "0"], "start"),
])
def test_plan_bad_input_exits_2_without_traceback(capsys, argv, name):
    assert main(["plan", *argv]) == 2
    err = capsys.readouterr().err
    assert f"'{name}'" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("make,needle", [
    (lambda d: str(d), "is a directory"), (lambda d: "", "empty path"), (lambda d: str(d / "p.jpg"), "must end in"),
    (lambda d: str(d / "f.txt" / "p.png"), "is not a directory"),
])
def test_plan_bad_plot_path_fails_before_work(capsys, tmp_path, monkeypatch, make, needle):
    from jaxdrive import path as jp

    (tmp_path / "f.txt").write_text("x")
    monkeypatch.setattr(jp, "plan_lane_change", lambda *a, **k: pytest.fail("planned before validating --plot"))
    assert main(["plan", "--plot", make(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxdrive plan: error: --plot:") and needle in err and "Traceback" not in err
