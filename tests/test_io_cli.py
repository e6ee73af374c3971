import json
import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from jaxdrive import cli, io
from jaxdrive.errors import ParameterError, check_range


def test_write_json_atomic_roundtrip(tmp_path):
    p = io.write_json(tmp_path / "a" / "r.json", {"x": np.float32(1.5), "a": np.arange(3)})
    assert json.loads(p.read_text()) == {"x": 1.5, "a": [0, 1, 2]}
    assert [q.name for q in p.parent.iterdir()] == ["r.json"]  # no temp files left


def test_failed_write_keeps_previous_file(tmp_path):
    p = io.write_json(tmp_path / "r.json", {"v": 1})
    with pytest.raises(TypeError):
        io.write_json(p, {"v": object()})
    assert json.loads(p.read_text()) == {"v": 1}
    assert sorted(q.name for q in tmp_path.iterdir()) == ["r.json"]


def test_interrupted_writer_never_leaves_partial_file(tmp_path):
    """A process killed while writing a large result leaves either the old file or the new one, whole."""
    target = tmp_path / "big.json"
    io.write_json(target, {"old": True})
    code = textwrap.dedent(f"""
        import sys, time
        from jaxdrive import io
        def slow_write(f):
            f.write('{{"new": [')
            f.flush()
            print('writing', flush=True)
            time.sleep(30)
            f.write('1]}}')
        io._atomic({str(target)!r}, slow_write, 'w')
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "writing"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert json.loads(target.read_text()) == {"old": True}


def test_check_range_message_names_parameter_and_range():
    with pytest.raises(ParameterError, match=r"'speed' must be in \(0, 40\]"):
        check_range("speed", -1.0, 0, 40, lo_open=True)
    with pytest.raises(ParameterError, match="finite"):
        check_range("speed", float("nan"), 0, 40)
    assert check_range("speed", 10, 0, 40) == 10.0


def test_cli_help_lists_commands(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "demo" in out


def test_cli_without_command_prints_help(capsys):
    assert cli.main([]) == 2
    assert "usage" in capsys.readouterr().out
