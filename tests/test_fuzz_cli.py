"""Fuzz suite over every subcommand's parser: generated bad values → exit 2 naming the parameter,
no traceback, no non-finite output, no work started. Harness and command table: tests/fuzz_helpers.py.

Budget: JAXDRIVE_FUZZ_EXAMPLES inputs in total over the CLI and params fuzz tests (default 420; 10000 for
`make test-all`)."""

import fuzz_helpers as fz
import pytest

EXAMPLES = fz.per_test_budget()
ENABLED = fz.enabled_commands()


@pytest.fixture(scope="module", autouse=True)
def _report():
    yield
    fz.write_report()


@pytest.mark.parametrize("command", ENABLED)
def test_bad_values_give_clear_errors(command, tmp_path):
    fails = fz.fuzz_command(command, EXAMPLES, str(tmp_path))
    assert fz.REPORT.counts[command]["tried"] > 0
    assert not fails, "\n" + fz.format_failures(fails)
