"""Multi-process faults: different arguments, an unreachable coordinator, a process killed or silent mid-run
(the watchdog), and runs resumed with another --num-processes."""

import json
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from dist_helpers import ENV, ROOT, assert_tables_equal, finish, flags, free_port, launch, parts, start

from jaxdrive import distributed

# ------------------------------------------------------------------------------------------- faults


def test_processes_with_different_arguments_refuse_before_work(tmp_path):
    def argv(i, port):
        return [sys.executable, "-m", "jaxdrive.cli", "train", "--steps", "10", "--envs", "8", "--chunk", "5",
                "--seed", str(3 + i), "--out", str(tmp_path / "run"), *flags(i, port, 2)]

    res = finish(start(argv, 2))
    for rc, _, err in res:
        assert rc == 2 and "were started with other arguments than process 0" in err, err[-2000:]
    assert "--seed: process 0 3, process 1 4" in res[1][2]
    assert not (tmp_path / "run" / "checkpoint.npz").exists()


def test_unreachable_coordinator_fails_within_dist_timeout(tmp_path):
    argv = [sys.executable, "-m", "jaxdrive.cli", "train", "--steps", "10", "--envs", "8", "--out", str(tmp_path / "r"),
            "--coordinator", f"127.0.0.1:{free_port()}", "--num-processes", "2", "--process-id", "1",
            "--dist-timeout", "2"]
    (rc, _, err), = finish([subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                              env=ENV, cwd=ROOT)])
    assert rc == 2 and "no coordinator answered within 2 s" in err and "--dist-timeout" in err, err[-2000:]
    assert not (tmp_path / "r").exists()


def test_dist_timeout_range_checked_without_the_other_flags(capsys):
    from jaxdrive import cli

    for v in ("0", "1e30", "nan"):
        assert cli.main(["train", "--out", "x", "--dist-timeout", v]) == 2
        assert "--dist-timeout" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------- watchdog

def watched(index, peers, timeout=600.0):  # silence bound far above any scheduling delay on a loaded machine
    """A Watchdog of process ``index`` over socket pairs to ``peers``; (dog, {peer: far end}, reports)."""
    far, conns, reports = {}, {}, []
    for k in peers:
        conns[k], far[k] = socket.socketpair()
    return distributed.Watchdog(index, conns, timeout, lambda peer, how: reports.append((peer, how))), far, reports


def read_until(sock, word):
    """Lines received on ``sock`` up to the first starting with ``word``."""
    sock.settimeout(120)  # a bound against a hang, not a timing assertion
    data = b""
    while not any(ln.startswith(word.encode()) for ln in data.split(b"\n")[:-1]):
        chunk = sock.recv(4096)
        if not chunk:
            break
        data += chunk
    return data.decode().splitlines()


def test_watchdog_reports_a_peer_whose_connection_closes_without_goodbye():
    dog, far, reports = watched(0, [1, 2])
    dog.start()
    far[2].close()  # process 2 killed: its socket closes, no "bye"
    assert dog.stopped.wait(120)
    assert reports == [(2, "(its connection closed without a goodbye: killed or crashed)")]
    relayed = [ln for ln in read_until(far[1], "dead") if ln != "ping"]  # process 0 tells process 1 which one
    assert relayed[:1] == ["dead 2 (its connection closed without a goodbye: killed or crashed)"]


def test_watchdog_goodbye_is_not_a_fault_and_a_relayed_death_is_named():
    dog, far, reports = watched(1, [0])
    dog.start()
    far[0].sendall(b"ping\ndead 3 (x)\n")  # process 0 relays: process 3 stopped
    assert dog.stopped.wait(120) and reports == [(3, "(x)")]
    dog, far, reports = watched(0, [1])
    dog.start()
    far[1].sendall(b"bye\n")
    far[1].close()
    assert dog.join(120)  # every peer ended: the watch is over, nothing reported
    assert reports == [] and dog.ended == {1} and not dog.stopped.is_set()


def test_watchdog_reports_a_silent_peer_after_its_timeout():
    dog, far, reports = watched(0, [1], timeout=1.0)
    t0 = time.monotonic()
    dog.start()
    assert dog.stopped.wait(120)
    assert reports == [(1, "answering (silent for more than 1 s)")] and time.monotonic() - t0 >= 1.0


def test_peer_stopped_message_names_the_process_and_the_timeout(monkeypatch):
    monkeypatch.setitem(distributed._STATE, "count", 4)
    monkeypatch.setitem(distributed._STATE, "index", 2)
    monkeypatch.setitem(distributed._STATE, "name", "jaxdrive sweep")
    m = distributed.peer_stopped_message(0, "(x)", 7.0)
    assert m.startswith("jaxdrive sweep: error: process 0 of 4 stopped (x); process 2 stops too (exit 69)")
    assert "--dist-timeout 7 s" in m and "--resume" in m
    assert "a peer process stopped" in distributed.peer_stopped_message(None, "(y)", 7.0)


def kill_one(tmp_path, victim, sig=signal.SIGKILL):
    """Two train processes; once the first checkpoint is written, ``sig`` to process ``victim``; the other's
    (returncode, stderr). The waits are generous bounds against a hang, not timing assertions."""
    out = tmp_path / "run"

    def argv(i, port):
        return [sys.executable, "-m", "jaxdrive.cli", "train", "--steps", "100000", "--envs", "64", "--chunk", "5",
                "--out", str(out), "--dist-timeout", "10", *flags(i, port, 2)]

    procs = start(argv, 2)
    survivor = procs[1 - victim]
    try:
        deadline = time.monotonic() + 900
        while not (out / "checkpoint.npz").exists() and survivor.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert (out / "checkpoint.npz").exists(), survivor.communicate()[1][-2000:]
        procs[victim].send_signal(sig)
        _, err = survivor.communicate(timeout=600)  # TimeoutExpired here is the hang this test forbids
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    return survivor.returncode, err


@pytest.mark.slow
@pytest.mark.parametrize("victim", [1, 0])
def test_a_process_killed_mid_run_makes_the_other_exit_with_a_jaxdrive_message(tmp_path, victim):
    """SIGKILL of process 1 (or of process 0, the coordinator) after the first chunk: the other exits with
    EXIT_PEER and one jaxdrive line naming the killed process and --dist-timeout, no JAX abort or traceback."""
    rc, err = kill_one(tmp_path, victim)
    assert rc == distributed.EXIT_PEER, err[-3000:]
    assert (f"jaxdrive train: error: process {victim} of 2 stopped (its connection closed without a goodbye"
            in err), err[-3000:]
    assert "--dist-timeout 10 s" in err and "Traceback" not in err and "Check failure" not in err


@pytest.mark.slow
def test_a_stopped_process_is_reported_after_dist_timeout(tmp_path):
    """SIGSTOP (alive, silent): the other reports it as silent for more than --dist-timeout 10 s."""
    rc, err = kill_one(tmp_path, 1, signal.SIGSTOP)
    assert rc == distributed.EXIT_PEER, err[-3000:]
    assert "process 1 of 2 stopped answering (silent for more than 10 s)" in err, err[-3000:]


# ------------------------------------------------------------------------------- resume with another N

@pytest.mark.slow
def test_sweep_killed_then_resumed_with_another_process_count_equals_an_uninterrupted_run(tmp_path):
    """A 2-process sweep SIGKILLed after its first chunk file and resumed by 1 process, and a 1-process sweep
    killed the same way and resumed by 2: results, curves and policies equal an uninterrupted 1-process run bit
    for bit (chunk c is a pure function of the spec, whichever process computes it)."""
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"style": "overtaking", "steps": 4000, "envs": 256, "chunk": 1, "eval_episodes": 4,
                                "axes": {"alpha": [0.5, 0.75], "seed": [0, 1, 2]}}))
    env = {**ENV, "JAXDRIVE_COMPILATION_CACHE": str(tmp_path / "xla")}  # one cache: the resumes do not recompile

    def argv(d, n, resume=False):
        return lambda i, port: [sys.executable, "-m", "jaxdrive.cli", "sweep", str(spec), "--out", str(d),
                                "--no-figures", "--json", *(["--resume"] if resume else []), *flags(i, port, n)]

    def start(d, n, resume=False):
        port = free_port()
        return [subprocess.Popen(argv(d, n, resume)(i, port), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True, env=env, cwd=ROOT) for i in range(n)]

    def kill_after_first_chunk(d, n):
        procs = start(d, n)
        try:
            deadline = time.monotonic() + 900  # a generous bound on start-up and compile, not a timing assertion
            while (not list((d / "chunks").glob("*.npz")) if (d / "chunks").exists() else True) and \
                    all(p.poll() is None for p in procs) and time.monotonic() < deadline:
                time.sleep(0.02)  # polling the file system
            for p in procs:
                p.send_signal(signal.SIGKILL)
        finally:
            out = [(p.wait(), p.stdout.read(), p.stderr.read()) for p in procs]
        # each killed, or (process 0) ended first by its watchdog on the other's death
        assert all(rc in (-signal.SIGKILL, distributed.EXIT_PEER) for rc, _, _ in out), [e[-2000:] for _, _, e in out]
        done = len(list((d / "chunks").glob("*.npz")))
        assert 1 <= done < 6 and not (d / "results.parquet").exists(), done  # killed mid-run
        return done

    ref = tmp_path / "ref"
    finish(start(ref, 1))
    assert (ref / "results.parquet").exists()
    for first, then in ((2, 1), (1, 2)):
        d = tmp_path / f"p{first}to{then}"
        kill_after_first_chunk(d, first)
        res = finish(start(d, then, resume=True))
        for rc, _, e in res:
            assert rc == 0, e[-3000:]
        doc = json.loads(res[0][1].strip().splitlines()[-1])
        assert doc["complete"] and doc["processes"] == then and doc["n_learners"] == 6
        for name in ("results", "curves"):
            assert_tables_equal(ref / f"{name}.parquet", d / f"{name}.parquet")
        assert np.array_equal(np.load(ref / "policies.npy"), np.load(d / "policies.npy"))


SAFETY_PACED = """
import argparse, json, sys, time
from pathlib import Path
from jaxdrive import distributed
from jaxdrive.workflows import safety
from jaxdrive.scenarios import dist as sd
out, n, i, port, paced = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], sys.argv[5] == "1"
if n > 1:
    distributed.initialize(argparse.Namespace(coordinator="127.0.0.1:" + port, num_processes=n, process_id=i))
class Paced(safety.SyntheticRunner):  # slow enough for the parent to kill it mid-campaign
    def __call__(self, p, s):
        time.sleep(0.3)
        return super().__call__(p, s)
dist = sd.from_dict({"name": "synthetic", "parameters": {
    "cutin_gap": {"dist": "uniform", "low": 1, "high": 80},
    "cutin_rel_speed": {"dist": "uniform", "low": -20, "high": 10},
    "event": {"dist": "categorical", "values": ["none", "cut_in"], "probs": [0.7, 0.3]}}})
res = safety.run(dist, out, runner=(Paced if paced else safety.SyntheticRunner)(0.5), scenes=6000, chunk=250,
                 progress=False, report=False, resume=True)
if distributed.is_writer():
    print(json.dumps({k: res[k] for k in ("scenes", "collisions", "collision_seeds", "collision_probability")}))
"""


@pytest.mark.slow
def test_safety_killed_then_resumed_with_another_process_count_equals_an_uninterrupted_run(tmp_path):
    """A 2-process campaign SIGKILLed after 2 of its 24 parts and resumed by 1 process, and the reverse: the
    result and every part equal an uninterrupted 1-process campaign."""
    def start(out, n, paced):
        port = free_port()
        return [subprocess.Popen([sys.executable, "-c", SAFETY_PACED, str(out), str(n), str(i), str(port),
                                  "1" if paced else "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                 env=ENV, cwd=ROOT) for i in range(n)]

    def done(out):
        main = out / "parts" / "main"
        return len(list(main.glob("*.parquet"))) if main.exists() else 0

    def run(out, n, paced=False):
        res = finish(start(out, n, paced))
        for rc, _, e in res:
            assert rc == 0, e[-3000:]
        return json.loads(res[0][1].strip().splitlines()[-1])

    ref = run(tmp_path / "ref", 1)
    assert ref["collisions"] > 0
    for first, then in ((2, 1), (1, 2)):
        out = tmp_path / f"p{first}to{then}"
        procs = start(out, first, paced=True)
        try:
            deadline = time.monotonic() + 1800  # a generous bound against a hang, not a timing assertion
            while done(out) < 2 and all(p.poll() is None for p in procs) and time.monotonic() < deadline:
                time.sleep(0.02)  # polling the file system
            for p in procs:
                p.send_signal(signal.SIGKILL)
        finally:
            ended = [(p.wait(), p.stderr.read()) for p in procs]
        assert all(rc in (-signal.SIGKILL, distributed.EXIT_PEER) for rc, _ in ended), [e[-2000:] for _, e in ended]
        assert 2 <= done(out) < 24, done(out)  # killed mid-campaign
        assert run(out, then) == ref
        for p in parts(tmp_path / "ref"):
            assert_tables_equal(tmp_path / "ref" / p, out / p)


@pytest.mark.slow
def test_train_resumed_with_another_process_count_equals_an_uninterrupted_run(tmp_path):
    """50 steps by 1 process resumed to 100 by 2, and 50 by 2 resumed by 1: q and visits equal 100 steps by 1."""
    def train(d, n, steps, resume=False):
        launch(lambda i, port: [sys.executable, "-m", "jaxdrive.cli", "train", "--steps", str(steps), "--envs", "64",
                                "--chunk", "25", "--lanes", "4", "--out", str(d), "--json",
                                *(["--resume"] if resume else []), *flags(i, port, n)], n)

    train(tmp_path / "ref", 1, 100)
    ref = np.load(tmp_path / "ref" / "q.npz")
    for first, then in ((1, 2), (2, 1)):
        d = tmp_path / f"p{first}to{then}"
        train(d, first, 50)
        train(d, then, 100, resume=True)
        got = np.load(d / "q.npz")
        assert np.array_equal(got["q"], ref["q"]) and np.array_equal(got["visits"], ref["visits"])
