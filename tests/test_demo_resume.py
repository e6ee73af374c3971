"""`jaxdrive demo --resume` on a damaged step result: by design the step is run again (exit 0), with a
message on stderr naming the file, and the rewritten result.json is a complete JSON object again. (The CLI fuzz
suite expects exit 2 from damaged run folders, so demo's run_dir family is left out there; this is its test.)"""

import json
import shutil

import pytest

from jaxdrive import cli


# b"{}" included: jaxdrive.workflows.demo.read_result takes an empty object as an unfinished step
@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """One finished `demo --only paths` folder; every test damages a copy of it."""
    out = tmp_path_factory.mktemp("demo") / "demo"
    assert cli.main(["demo", "--only", "paths", "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize("damage", [b"\x00\xff\x13 not json", b"", b"{}", b'{"W": 4.0, "kappa_max": [0.05'])
def test_damaged_step_result_is_run_again_naming_the_file(finished, tmp_path, capsys, damage):
    out = tmp_path / "demo"
    shutil.copytree(finished, out)
    done = out / "paths" / "result.json"
    good = json.loads(done.read_text())
    capsys.readouterr()
    done.write_bytes(damage)
    assert cli.main(["demo", "--only", "paths", "--out", str(out), "--resume", "--json"]) == 0
    cap = capsys.readouterr()
    assert str(done) in cap.err and "running the step again" in cap.err and "Traceback" not in cap.err
    again = json.loads(done.read_text())
    assert again.keys() == good.keys() and again["kappa_max"] == good["kappa_max"]
    assert json.loads(cap.out.strip().splitlines()[-1])["results"]["paths"]["W"] == good["W"]
    assert cli.main(["demo", "--only", "paths", "--out", str(out), "--resume"]) == 0  # now intact: skipped
    assert "already done, skipped" in capsys.readouterr().err
