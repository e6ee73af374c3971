import importlib.util
from pathlib import Path

import pytest
from scipy.stats import binomtest

_spec = importlib.util.spec_from_file_location(
    "monte_carlo", Path(__file__).resolve().parents[1] / "experiments" / "monte_carlo.py")
mc = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(mc)


@pytest.mark.parametrize("k,n", [(0, 10), (0, 1024), (3, 1000), (50, 100), (1000, 1000), (7, 13)])
def test_wilson_interval_matches_scipy(k, n):
    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    lo, hi = mc.wilson(k, n)
    assert lo == pytest.approx(ci.low, abs=1e-9)
    assert hi == pytest.approx(ci.high, abs=1e-9)


def test_run_rejects_bad_sizes(tmp_path):
    from jaxdrive.errors import ParameterError

    with pytest.raises(ParameterError, match="scenes"):
        mc.run(tmp_path, scenes=0)
    with pytest.raises(ParameterError, match="seconds"):
        mc.run(tmp_path, scenes=4, seconds=0.5)
