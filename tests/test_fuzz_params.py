"""Fuzz suite over every params class / constructor: generated bad values of each numeric field
(non-finite, huge, wrong type, bad arrays, bad tuple elements) → ParameterError naming the field.
Targets: fuzz_helpers.PARAM_TARGETS; budget: JAXDRIVE_FUZZ_EXAMPLES in total (see test_fuzz_cli.py)."""

import fuzz_helpers as fz
import pytest

EXAMPLES = fz.per_test_budget()
ENABLED = fz.enabled_params()


@pytest.fixture(scope="module", autouse=True)
def _report():
    yield
    fz.write_report()


@pytest.mark.parametrize("target", ENABLED)
def test_bad_params_raise_parameter_error_naming_the_field(target):
    fails = fz.fuzz_params(target, EXAMPLES)
    assert fz.REPORT.counts[f"params:{target}"]["tried"] > 0
    assert not fails, "\n" + fz.format_failures(fails)
