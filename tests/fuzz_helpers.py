"""Fuzz harness for the `jaxdrive` CLI and the params classes: generated bad values must give a clear
error (exit 2 / ParameterError) naming the parameter, no traceback and no non-finite number in any output.

Everything runs in-process through ``jaxdrive.cli.main(argv)`` (argparse's SystemExit(2) counts as exit 2), in a
fresh working folder per example, under a generous wall-clock cap against hangs (``JAXDRIVE_FUZZ_TIMEOUT`` s,
default 600): validation must fail before any compile, so a failing example costs milliseconds; one that did
real work on a bad value exits 0 or hits the cap (a failure either way). Outcomes are counted per command
instead of stopping at the first failure, so one run gives the counts (inputs tried, clear errors, tracebacks,
non-finite outputs).

To enable another command or flag, add a ``Command`` to ``COMMANDS`` (flags are read from the parser; ``kinds``
classifies the string-valued ones, ``ranges`` adds documented numeric ranges to fuzz just outside). To keep a
case out of the default suite until it is fixed, add ``(command, flag, family)`` to ``KNOWN_FAILING``.

Run a large budget and write the counts:
    JAXDRIVE_FUZZ_EXAMPLES=10000 JAXDRIVE_FUZZ_REPORT=fuzz.json \\
        .venv/bin/pytest tests/test_fuzz_cli.py tests/test_fuzz_params.py
(``JAXDRIVE_FUZZ_ALL=1`` also runs the KNOWN_FAILING cases.)
"""

from __future__ import annotations

import contextlib
import io as _stdio
import json
import math
import os
import re
import shutil
import signal
import tempfile
import time
import traceback
from collections import Counter, defaultdict
from dataclasses import dataclass, field

from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

# a backstop against a hang, not a speed test: a bad value fails in milliseconds, and one that starts real work
# on the tiny base argv is caught by its exit code (0) long before this cap, even on a loaded machine
TIMEOUT_S = float(os.environ.get("JAXDRIVE_FUZZ_TIMEOUT", "600"))
RUN_ALL = os.environ.get("JAXDRIVE_FUZZ_ALL", "") not in ("", "0")
SEED_RUNS = os.environ.get("JAXDRIVE_FUZZ_SEED_RUNS", "1" if RUN_ALL else "") not in ("", "0")  # real run folders
# Fork mode: each example in a forked child killed at the cap (a compile cannot be interrupted in-process);
# default with JAXDRIVE_FUZZ_ALL, where known-failing cases may start real work.
FORK = os.environ.get("JAXDRIVE_FUZZ_FORK", "1" if RUN_ALL else "") not in ("", "0")
# the default budget (make test) draws the same examples every run; a set JAXDRIVE_FUZZ_EXAMPLES draws fresh ones
DERANDOMIZE = "JAXDRIVE_FUZZ_EXAMPLES" not in os.environ
DEFAULT_TOTAL = 420  # examples over all fuzz tests in `make test` (~20 each); JAXDRIVE_FUZZ_EXAMPLES overrides


def enabled_commands():
    """Registered commands with at least one case outside KNOWN_FAILING."""
    out = []
    for c in COMMANDS:
        flags = command_flags(COMMANDS[c])
        if flags is not None and case_options(COMMANDS[c], flags):
            out.append(c)
    return out


def enabled_params():
    """Existing params targets with at least one case outside KNOWN_FAILING_PARAMS."""
    out = []
    for k in PARAM_TARGETS:
        t = PARAM_TARGETS[k]
        if t.base and not any(f[0] == k for f in KNOWN_FAILING_PARAMS):  # its base instance costs a gain design:
            if resolve(t.target) is not None:  # built when the test runs (which asserts that it tried a case)
                out.append(k)
            continue
        try:
            if _param_options(k):
                out.append(k)
        except LookupError:
            pass
    return out


def per_test_budget() -> int:
    """JAXDRIVE_FUZZ_EXAMPLES (total inputs over every CLI and params fuzz test) split evenly over them."""
    total = int(os.environ.get("JAXDRIVE_FUZZ_EXAMPLES", DEFAULT_TOTAL))
    n = len(enabled_commands()) + len(enabled_params())
    return max(5, -(-total // max(n, 1)))


PREIMPORT = ("jaxdrive.path", "jaxdrive.mdp", "jaxdrive.sim", "jaxdrive.tracking", "jaxdrive.workflows.safety",
             "jaxdrive.workflows.sweep", "jaxdrive.render", "jaxdrive.workflows.demo.report", "matplotlib.pyplot")


# ---------------------------------------------------------------------------------------------- the table
@dataclass(frozen=True)
class Command:
    """One subcommand: a cheap valid base argv (``{tmp}`` = the example's folder) and how to fuzz its flags.

    kinds: flag → "out_file" | "out_dir" | "in_file" | "run_dir" | "text" for string flags (unlisted string
    flags without choices are "text": only empty/blank values are generated); numeric flags are found from the
    parser's type. suffixes: flag → accepted output extensions (adds the wrong-extension family). ranges:
    flag → (lo, hi) documented range (adds values just outside it). files: in_file flag → extension.
    run_dir: flag → (extra argv, {file name: damage family list}) for damaged run folders. skip: flags not fuzzed.
    base_files: {relative path: bytes} written into every example folder (e.g. a valid spec for the base argv).
    aliases: flag → more names a message may use for it (e.g. the library's keyword).
    seed_runs: flag → (argv making a real run folder ``{dir}``, extra argv to resume it, files to damage): the
    "run_dir_real" family copies that folder (made once, only with SEED_RUNS: it costs a real run), damages one
    file and also requires that the failed resume leaves every file of the folder byte-identical.
    """

    name: str
    base: tuple = ()
    kinds: dict = field(default_factory=dict)
    suffixes: dict = field(default_factory=dict)
    ranges: dict = field(default_factory=dict)
    files: dict = field(default_factory=dict)
    run_dirs: dict = field(default_factory=dict)
    skip: tuple = ()
    base_files: dict = field(default_factory=dict)
    aliases: dict = field(default_factory=dict)
    seed_runs: dict = field(default_factory=dict)


COMMANDS = {
    "plan": Command("plan", ("--json",), kinds={"--plot": "out_file"}, suffixes={"--plot": (".png", ".pdf", ".svg")},
                    ranges={"--width": (0.1, 100.0), "--kappa-max": (1e-4, 10.0), "--n": (5, 1_000_001)}),
    "track": Command("track", ("--speed", "10", "--kappa-max", "0.1", "--json"), kinds={"--plot": "out_file"},
                     suffixes={"--plot": (".png",)}, ranges={"--speed": (1.0, 40.0)}),
    "train": Command("train", ("--out", "{tmp}/run", "--steps", "1", "--envs", "1", "--chunk", "1", "--json"),
                     kinds={"--out": "out_dir", "--weights": "in_file"}, files={"--weights": ".json"},
                     ranges={"--lanes": (2, 6)}, aliases={"--lanes": ("n_lanes",)},
                     run_dirs={"--out": (("--resume",), {"config.json": "json", "checkpoint.npz": "npz"})},
                     seed_runs={"--out": (("train", "--out", "{dir}", "--steps", "1", "--envs", "1", "--chunk", "1"),
                                          ("--resume",), ("config.json", "checkpoint.npz"))}),
    "solve": Command("solve", ("--lanes", "2", "--json"), kinds={"--out": "out_dir", "--weights": "in_file"},
                     files={"--weights": ".json"}, ranges={"--lanes": (2, 6), "--gamma": (0.0, 0.999)},
                     aliases={"--lanes": ("n_lanes",)}),
    "simulate": Command("simulate", ("--seconds", "1", "--scenes", "1", "--json"),
                        kinds={"--gif": "out_file", "--png": "out_file", "--policy": "in_file", "--scenario": "text",
                               "--controller": "in_file"},
                        suffixes={"--gif": (".gif",), "--png": (".png",)},
                        files={"--policy": ".npz", "--controller": ".json"}, aliases={"--fidelity": ("fidelity",)}),
    "sweep": Command("sweep", ("{tmp}/spec.json", "--out", "{tmp}/sw", "--json"),
                     kinds={"spec": "in_file", "--out": "out_dir"}, files={"spec": ".json"},
                     base_files={"spec.json": b'{"steps": 1, "envs": 1}'}),
    "safety": Command("safety", ("--scenario", "cut-in", "--out", "{tmp}/s", "--scenes", "1", "--seconds", "1",
                                 "--json"),
                      kinds={"--out": "out_dir", "--policy": "in_file", "--scenario-dist": "in_file",
                             "--scenario": "text"},
                      files={"--policy": ".npz", "--scenario-dist": ".json"}),
    "tune": Command("tune", ("{tmp}/spec.json", "--out", "{tmp}/t", "--steps", "0", "--json"),
                    kinds={"spec": "in_file", "--out": "out_dir"}, files={"spec": ".json"},
                    base_files={"spec.json": b"{}"}, ranges={"--steps": (0, 100_000)}),
    # no run_dir family for demo: by design, --resume with a damaged or empty step result.json runs that step
    # again (exit 0, saying so on stderr and naming the file), not exit 2; tests/test_demo_resume.py checks it.
    "demo": Command("demo", ("--only", "paths", "--out", "{tmp}/demo", "--json"), kinds={"--out": "out_dir"}),
}

# (command, flag, family) kept out of the default suite until fixed; JAXDRIVE_FUZZ_ALL=1 runs them too.
# Found by the surveys (JAXDRIVE_FUZZ_ALL=1) of 2026-12-15 10:50 and 11:15; see the issue-10 report.
KNOWN_FAILING: set = set()  # every family passes; add (command, flag, family) here only while a fix is pending


# ---------------------------------------------------------------------------------------------- value families
NONFINITE = ["nan", "NaN", "-nan", "inf", "-inf", "+inf", "Infinity", "-Infinity", "1e400", "-1e400"]
TEXT = ["", " ", "abc", "1,5", "0x10", "None", "true", "1e", "--"]
HUGE = ["1e30", "-1e30", "1e308", "-1e308", "1.7976931348623157e308", "1e20", "-1e20"]
TINY_OUT = ["1e-30", "-1e-30", "0", "-0", "-1"]  # only for flags with a documented range excluding them


def _float_str(x: float) -> str:
    return repr(float(x))


def huge_floats():
    return st.floats(min_value=1e20, max_value=1e308).flatmap(
        lambda x: st.sampled_from([_float_str(x), _float_str(-x)]))


def huge_ints():
    return st.one_of(st.integers(min_value=2**64, max_value=10**40), st.integers(min_value=-10**40, max_value=-2**64),
                     st.sampled_from([10**30, -10**30, 2**63, 2**64])).map(str)


def families(cmd: Command, flag: str, kind: str):
    """{family name: strategy of argv value strings} for one flag."""
    fam = {}
    if kind in ("float", "int"):
        fam["nonfinite"] = st.sampled_from(NONFINITE)
        fam["text"] = st.sampled_from(TEXT)
        fam["huge"] = huge_ints() if kind == "int" else st.one_of(st.sampled_from(HUGE), huge_floats())
        if kind == "int":
            fam["fraction"] = st.sampled_from(["1.5", "1e3", "2.0", "-0.5"])
        rng = cmd.ranges.get(flag)
        if rng is not None:
            lo, hi = rng
            if kind == "int":
                fam["below"] = st.integers(min_value=lo - 10**6, max_value=lo - 1).map(str)
                fam["above"] = st.integers(min_value=hi + 1, max_value=hi + 10**9).map(str)
            else:
                fam["below"] = st.one_of(st.floats(min_value=-1e6, max_value=lo, exclude_max=True).map(_float_str),
                                         st.sampled_from([t for t in TINY_OUT if float(t) < lo]))
                fam["above"] = st.floats(min_value=hi, max_value=1e19, exclude_min=True).map(_float_str)
    elif kind == "out_file":
        suf = cmd.suffixes.get(flag, (".png",))[0]
        fam["path_dir"] = st.just("{tmp}")
        fam["path_parent_file"] = st.just("{tmp}/file.txt/x" + suf)
        fam["path_unwritable"] = st.just("/proc/jaxdrive-fuzz/x" + suf)
        fam["path_empty"] = st.sampled_from(["", " "])
        fam["path_too_long"] = st.integers(260, 600).map(lambda n: "{tmp}/" + "a" * n + suf)
        if flag in cmd.suffixes:
            fam["path_bad_ext"] = st.sampled_from(["{tmp}/x.zzz", "{tmp}/x", "{tmp}/x.png.txt", "{tmp}/.png"]).filter(
                lambda p: os.path.splitext(p)[1].lower() not in cmd.suffixes[flag])
    elif kind == "out_dir":
        fam["path_file"] = st.just("{tmp}/file.txt")
        fam["path_parent_file"] = st.just("{tmp}/file.txt/sub")
        fam["path_unwritable"] = st.just("/proc/jaxdrive-fuzz")
        fam["path_empty"] = st.sampled_from(["", " "])
        fam["path_too_long"] = st.integers(260, 600).map(lambda n: "{tmp}/" + "a" * n)
    elif kind == "in_file":
        ext = cmd.files.get(flag, ".json")
        fam["file_missing"] = st.just("{tmp}/missing" + ext)
        fam["file_is_dir"] = st.just("{tmp}")
        fam["path_empty"] = st.sampled_from(["", " "])
        fam["file_damaged"] = damaged_file(ext).map(lambda c: ("{tmp}/input" + ext, {"input" + ext: c}))
    elif kind == "run_dir_real":
        _, extra, names = cmd.seed_runs[flag]
        fam["run_dir_real"] = st.tuples(st.sampled_from(names), st.sampled_from(REAL_DAMAGE), st.integers(0, 99)).map(
            lambda t: ("{tmp}/rundir", t, extra))
    elif kind == "run_dir":
        extra, files = cmd.run_dirs[flag]
        fam["run_dir_damaged"] = damaged_folder(files).map(lambda fs: ("{tmp}/rundir", fs, extra))
    elif kind == "text":
        fam["text_empty"] = st.sampled_from(["", " "])
    return fam


def damaged_file(ext: str):
    """Contents (bytes) of a damaged input file of the given kind."""
    common = st.one_of(st.just(b""), st.binary(min_size=1, max_size=64))
    if ext == ".json":
        return st.one_of(common, st.sampled_from([
            b"{", b'{"a": ', b"[1, 2", b"null", b'"text"', b"[]", b"[1, 2, 3]", b'["a", "b", "c", "d", "e", "f", "g",'
            b' "h", "i"]', b"[1e308, 1e308, 1e308, 1e308, 1e308, 1e308, 1e308, 1e308, 1e308]",
            b"[NaN, 1, 1, 1, 1, 1, 1, 1, 1]", b"[Infinity, 1, 1, 1, 1, 1, 1, 1, 1]", b'{"no_such_key": 1}',
            b'{"x": "abc"}', b"1e999"]))
    if ext in (".npz", ".npy"):
        return st.one_of(common, st.sampled_from(["npz_wrong_key", "npz_nan", "npz_strings", "npz_truncated",
                                                  "npy_wrong_shape"]))
    return common


def damaged_folder(files: dict):
    """{relative path: content or None (absent)} with at least one file damaged or missing."""
    per = {}
    for rel, kind in files.items():
        per[rel] = st.one_of(st.none(), damaged_file("." + kind))
    return st.fixed_dictionaries(per)


def _npz_bytes(kind: str) -> bytes:
    import numpy as np

    buf = _stdio.BytesIO()
    if kind == "npz_wrong_key":
        np.savez(buf, nothing=np.zeros(3))
    elif kind == "npz_nan":
        np.savez(buf, q=np.full((3, 320, 5), np.nan, np.float32))
    elif kind == "npz_strings":
        np.savez(buf, q=np.array(["a", "b"]))
    elif kind == "npy_wrong_shape":
        np.save(buf, np.zeros((2, 2), np.float32))
    else:  # npz_truncated
        np.savez(buf, q=np.zeros((3, 320, 5), np.float32))
        return buf.getvalue()[:100]
    return buf.getvalue()


def _write(path, content):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    if isinstance(content, str):
        content = _npz_bytes(content)
    with open(path, "wb") as f:
        f.write(content)


# ---------------------------------------------------------------------------------------------- flags from the parser
@dataclass(frozen=True)
class Flag:
    flag: str  # option string, or the dest of a positional
    kind: str
    dest: str
    nargs: int
    positional: bool
    metavar: str = ""


def command_flags(cmd: Command):
    """The fuzzable flags of a subcommand, read from jaxdrive.cli's parser (None if the command is absent)."""
    from jaxdrive import cli

    sub = cli.build_parser()._subparsers._group_actions[0].choices
    if cmd.name not in sub:
        return None
    out = []
    for a in sub[cmd.name]._actions:
        if a.dest == "help" or a.nargs == 0 or a.choices is not None:
            continue  # flags without values and choice flags: argparse's own (fine) errors
        flag = a.option_strings[0] if a.option_strings else a.dest
        if flag in cmd.skip:
            continue
        nargs = a.nargs if isinstance(a.nargs, int) else 1
        number = getattr(a.type, "kind", a.type)  # errors.FlagNumber: the number type behind the range
        if number is float:
            kind = "float"
        elif number is int:
            kind = "int"
        else:
            kind = cmd.kinds.get(flag, "text")
        mv = a.metavar if isinstance(a.metavar, str) else ""
        out.append(Flag(flag, kind, a.dest, nargs, not a.option_strings, mv))
        if flag in cmd.run_dirs:
            out.append(Flag(flag, "run_dir", a.dest, 1, not a.option_strings, mv))
        if flag in cmd.seed_runs and SEED_RUNS:
            out.append(Flag(flag, "run_dir_real", a.dest, 1, not a.option_strings, mv))
    return out


def names_for(flag: Flag):
    names = {flag.dest, flag.dest.replace("_", "-")}
    if not flag.positional:
        names.add(flag.flag)
    if flag.metavar and flag.positional:  # argparse and commands call a positional by its metavar
        names.add(flag.metavar)
    return names


@dataclass
class Case:
    flag: Flag
    family: str
    values: list  # argv strings for the flag (nargs of them)
    files: dict  # relative path → content to create in the example folder
    extra: tuple = ()  # more argv (e.g. --resume)
    file_names: tuple = ()  # names a damaged-file message may cite instead of the flag
    real: tuple = ()  # run_dir_real: (flag, file to damage, damage kind, index)


def case_options(cmd: Command, flags):
    """[(flag, family, value strategy)] for one command, KNOWN_FAILING excluded unless RUN_ALL."""
    return [(f, fam, strat) for f in flags for fam, strat in families(cmd, f.flag, f.kind).items()
            if RUN_ALL or (cmd.name, f.flag, fam) not in KNOWN_FAILING]


def case_strategy(cmd: Command, options):
    """Strategy of Cases drawn over the given (flag, family, value strategy) options."""
    if not options:
        return None

    def build(opt, raw, pos):
        f, fam, _ = opt
        files, extra, names = {"file.txt": b"not a folder", **cmd.base_files}, (), ()
        real = ()
        if fam == "run_dir_real":
            raw, (target, kind, idx), extra = raw
            real = (f.flag, target, kind, idx)
            names = (os.path.basename(target),)
        elif fam == "file_damaged":
            raw, files_ = raw
            files.update(files_)
            names = tuple(files_)
        elif fam == "run_dir_damaged":
            raw, fs, extra = raw
            files.update({f"rundir/{k}": v for k, v in fs.items() if v is not None})
            names = tuple(os.path.basename(k) for k in fs)
            files["rundir/.exists"] = b""
        values = ["0"] * f.nargs
        values[pos % f.nargs] = raw
        names += tuple(cmd.aliases.get(f.flag, ()))
        return Case(f, fam, values, files, extra, names, real)

    return st.sampled_from(options).flatmap(
        lambda opt: st.builds(build, st.just(opt), opt[2], st.integers(0, 4)))


# ---------------------------------------------------------------------------------------------- running one example
class FuzzTimeout(BaseException):
    """Raised by SIGALRM inside a command that kept working on a bad value."""


def _alarm(signum, frame):
    raise FuzzTimeout()


NONFINITE_TEXT = re.compile(r"(?<![A-Za-z_])(nan|inf|infinity)(?![A-Za-z_])", re.IGNORECASE)


def nonfinite_in(text: str) -> bool:
    """True if any stdout line holds a non-finite number (JSON: NaN/Infinity constants or overflowing literals;
    other text: a nan/inf word)."""
    bad = []

    def const(name):
        bad.append(name)
        return 0.0

    def flt(s):
        v = float(s)
        if not math.isfinite(v):
            bad.append(s)
        return v

    for line in text.splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            json.loads(line, parse_constant=const, parse_float=flt)
        except ValueError:
            if NONFINITE_TEXT.search(line):
                return True
        if bad:
            return True
    return False


@dataclass
class Outcome:
    category: str  # clear | accepted | traceback | timeout | unnamed | wrong_code | nonfinite
    rc: object
    stderr: str
    stdout: str
    detail: str
    seconds: float


def run_cli(argv, cwd, timeout=TIMEOUT_S):
    """Run jaxdrive.cli.main(argv) in cwd under a wall-clock cap; returns (rc, stdout, stderr, exc_text, timed_out)."""
    return _run_forked(argv, cwd, timeout) if FORK else _run_here(argv, cwd, timeout)


def _run_here(argv, cwd, timeout):
    from jaxdrive import cli

    out, err = _stdio.StringIO(), _stdio.StringIO()
    old_cwd = os.getcwd()
    old = signal.signal(signal.SIGALRM, _alarm)
    rc, exc, timed_out = None, None, False
    os.chdir(cwd)
    try:
        signal.setitimer(signal.ITIMER_REAL, timeout)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                rc = cli.main(list(argv))
            except SystemExit as e:
                rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except FuzzTimeout:
        timed_out = True
    except Exception as e:  # a traceback: the bug the suite looks for
        tb = traceback.extract_tb(e.__traceback__)
        where = next((f"{fr.filename.split('/work/main/')[-1]}:{fr.lineno}" for fr in reversed(tb)
                      if "/jaxdrive/" in fr.filename or "/kernels/" in fr.filename), "?")
        exc = f"{type(e).__name__}: {str(e)[:200]} [{where}]"
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
        os.chdir(old_cwd)
    return rc, out.getvalue(), err.getvalue(), exc, timed_out


_PREIMPORTED = []


def _run_forked(argv, cwd, timeout):
    import importlib
    import pickle
    import warnings

    if not _PREIMPORTED:  # imports only (no backend, no compile) so children start warm and fork stays safe
        for m in PREIMPORT:
            with contextlib.suppress(Exception):
                importlib.import_module(m)
        _PREIMPORTED.append(True)
    r, w = os.pipe()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pid = os.fork()
    if pid == 0:  # child: run, send the result, leave without any teardown
        code = 1
        try:
            os.close(r)
            res = _run_here(argv, cwd, 10 * timeout)
            with os.fdopen(w, "wb") as f:
                pickle.dump(res, f)
            code = 0
        finally:
            os._exit(code)
    os.close(w)
    chunks, deadline = [], time.monotonic() + timeout
    import select

    timed_out = False
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            timed_out = True
            break
        ready, _, _ = select.select([r], [], [], left)
        if ready:
            b = os.read(r, 1 << 16)
            if not b:
                break
            chunks.append(b)
    os.close(r)
    if timed_out:
        os.kill(pid, signal.SIGKILL)
    os.waitpid(pid, 0)
    if timed_out:
        return None, "", "", None, True
    try:
        return pickle.loads(b"".join(chunks))
    except Exception:
        return None, "", "", "child died without a result (crash)", False


def classify(case: Case, rc, stdout, stderr, exc, timed_out, seconds) -> Outcome:
    def o(cat, detail=""):
        return Outcome(cat, rc, stderr[-2000:], stdout[-2000:], detail, seconds)

    if timed_out:
        return o("timeout", f"still running after {TIMEOUT_S:g} s")
    if exc is not None or "Traceback (most recent call last)" in stderr:
        return o("traceback", exc or stderr.strip().splitlines()[-1])
    if nonfinite_in(stdout):
        return o("nonfinite", stdout.strip()[:300])
    if rc == 0:
        return o("accepted", "exit 0 for a bad value")
    if rc != 2:
        return o("wrong_code", f"exit {rc}: {stderr.strip()[-200:]}")
    names = names_for(case.flag) | set(case.file_names)
    if not any(re.search(r"(?<![A-Za-z0-9_])" + re.escape(n) + r"(?![A-Za-z0-9_])", stderr) for n in names):
        return o("unnamed", f"message does not name {sorted(names)}: {stderr.strip()[-200:]}")
    return o("clear")


# ---------------------------------------------------------------------------------------------- fuzzing a command
@dataclass
class Report:
    """Counts per command and the first failing examples per (flag, family, category)."""

    counts: dict = field(default_factory=lambda: defaultdict(Counter))
    failures: dict = field(default_factory=lambda: defaultdict(list))
    seconds: dict = field(default_factory=lambda: defaultdict(float))

    def add(self, cmd, case, argv, outcome: Outcome):
        self.counts[cmd]["tried"] += 1
        self.counts[cmd][outcome.category] += 1
        self.seconds[cmd] += outcome.seconds
        if outcome.category != "clear":
            key = (cmd, case.flag.flag, case.family, outcome.category)
            if len(self.failures[key]) < 3:
                self.failures[key].append({"argv": argv, "detail": outcome.detail, "rc": outcome.rc})

    def failing(self, cmd=None):
        return {k: v for k, v in self.failures.items() if cmd is None or k[0] == cmd}

    def as_json(self):
        return {"counts": {k: dict(v) for k, v in self.counts.items()},
                "seconds": {k: round(v, 2) for k, v in self.seconds.items()},
                "failures": [{"command": k[0], "flag": k[1], "family": k[2], "category": k[3], "examples": v}
                             for k, v in sorted(self.failures.items())]}


REPORT = Report()


def _fill(s, tmp):
    return s.replace("{tmp}", tmp)


def run_case(name: str, case: Case, root: str, report: Report, counter=[0]):  # noqa: B006 (example counter)
    cmd = COMMANDS[name]
    counter[0] += 1
    tmp = os.path.join(root, f"ex{counter[0]}")
    os.makedirs(tmp)
    try:
        for rel, content in case.files.items():
            _write(os.path.join(tmp, rel), content)
        before = _damage_real(cmd, case, os.path.join(tmp, "rundir")) if case.real else None
        values = [_fill(v, tmp) for v in case.values]
        base = [_fill(a, tmp) for a in cmd.base]
        if case.flag.positional:  # replace the base's positional (its first item) by the fuzzed value
            argv = [name, *values, *base[1:], *case.extra]
        else:
            argv = [name, *base, case.flag.flag, *values, *case.extra]
        t0 = time.perf_counter()
        res = run_cli(argv, tmp)
        outcome = classify(case, *res, time.perf_counter() - t0)
        if before is not None and outcome.category == "clear" and _snapshot(os.path.join(tmp, "rundir")) != before:
            outcome = Outcome("rewrote", outcome.rc, outcome.stderr, outcome.stdout,
                              "the failed resume changed files of the run folder", outcome.seconds)
        shown = [a.replace(tmp, "{tmp}") for a in argv[:12]]
        report.add(name, case, shown + ([f"(damaged {case.real[1]}: {case.real[2]})"] if case.real else []), outcome)
        return outcome
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


REAL_DAMAGE = ("absent", "empty", "random", "truncated", "drop_key", "nan", "wrong_dtype", "wrong_shape", "json_text",
               "json_empty_object", "json_wrong_type")
_SEEDS = {}


def _seed_folder(cmd: Command, flag: str) -> str:
    """A real run folder for cmd's seed_runs[flag], made once per process (a real, small run)."""
    key = (cmd.name, flag)
    if key not in _SEEDS:
        d = tempfile.mkdtemp(prefix=f"fuzz-seed-{cmd.name}-")
        argv = [a.replace("{dir}", os.path.join(d, "run")) for a in cmd.seed_runs[flag][0]]
        import subprocess
        import sys

        # a separate process: no XLA backend in this one, so fork mode stays safe
        p = subprocess.run([sys.executable, "-m", "jaxdrive.cli", *argv], cwd=d, capture_output=True, text=True,
                           timeout=3600, env={**os.environ, "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu")})
        if p.returncode != 0:
            raise RuntimeError(f"seed run {argv} failed: rc={p.returncode} {p.stderr[-300:]}")
        _SEEDS[key] = os.path.join(d, "run")
    return _SEEDS[key]


def _snapshot(folder):
    out = {}
    for dp, _, fs in os.walk(folder):
        for f in fs:
            with open(os.path.join(dp, f), "rb") as h:
                out[os.path.relpath(os.path.join(dp, f), folder)] = h.read()
    return out


def _damage_real(cmd: Command, case: Case, dst: str):
    """Copy the seed run folder to dst, damage one file as case.real says; returns the folder's snapshot."""
    import numpy as np

    flag, target, kind, idx = case.real
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(_seed_folder(cmd, flag), dst)
    path = os.path.join(dst, target)
    data = open(path, "rb").read()
    rng = np.random.default_rng(idx)
    if kind == "absent":
        os.unlink(path)
    elif kind == "empty":
        data = b""
    elif kind == "random":
        data = rng.bytes(max(1, len(data)))
    elif kind == "truncated":
        data = data[: int(len(data) * (idx % 90 + 5) / 100)]
    elif target.endswith(".npz") and kind in ("drop_key", "nan", "wrong_dtype", "wrong_shape"):
        with np.load(path, allow_pickle=False) as z:
            arrs = {k: z[k] for k in z.files}
        k = sorted(arrs)[idx % len(arrs)]
        if kind == "drop_key":
            del arrs[k]
        elif kind == "nan":
            fl = [n for n in sorted(arrs) if arrs[n].dtype.kind == "f"] or [k]
            k = fl[idx % len(fl)]
            arrs[k] = np.full(arrs[k].shape, np.nan)
        elif kind == "wrong_dtype":
            arrs[k] = arrs[k].astype(str) if arrs[k].dtype.kind != "U" else arrs[k].astype(float)
        else:
            arrs[k] = np.zeros(arrs[k].shape + (2,), arrs[k].dtype)
        buf = _stdio.BytesIO()
        np.savez(buf, **arrs)
        data = buf.getvalue()
    elif target.endswith(".json"):
        try:
            obj = json.loads(data)
        except ValueError:
            obj = None
        if kind == "json_empty_object" or not isinstance(obj, dict) or not obj:
            data = b"{}"
        elif kind in ("drop_key", "json_wrong_type"):
            k = sorted(obj)[idx % len(obj)]
            if kind == "drop_key":
                del obj[k]
            else:
                obj[k] = "abc" if not isinstance(obj[k], str) else [1, 2]
            data = json.dumps(obj).encode()
        else:  # nan / wrong_dtype / wrong_shape / json_text on a JSON file
            data = b'"text"' if kind == "json_text" else json.dumps({k: float("nan") for k in obj}).encode()
    else:  # JSON damage kinds on an .npz: plain text
        data = b'{"not": "an npz"}'
    if kind != "absent":
        with open(path, "wb") as h:
            h.write(data)
    return _snapshot(dst)


def _flags_of(name):
    flags = command_flags(COMMANDS[name])
    if flags is None:
        raise LookupError(f"command {name!r} is not registered in jaxdrive.cli")
    return flags


def _drive(name, options, n_examples, root, report):
    strat = case_strategy(COMMANDS[name], options)
    if strat is None:
        return

    @settings(max_examples=n_examples, deadline=None, database=None, phases=[Phase.generate], derandomize=DERANDOMIZE,
              suppress_health_check=list(HealthCheck))
    @given(case=strat)
    def one(case):
        run_case(name, case, root, report)

    one()


def fuzz_command(name: str, n_examples: int, root: str, report: Report = REPORT):
    """Drive one subcommand with n_examples generated bad values; returns its failures (empty = all clear)."""
    _drive(name, case_options(COMMANDS[name], _flags_of(name)), n_examples, root, report)
    return report.failing(name)


def survey_command(name: str, per_option: int, root: str, report: Report = REPORT):
    """Inventory: per_option examples of every (flag, family) of one command (KNOWN_FAILING included when
    RUN_ALL); returns its failures."""
    for opt in case_options(COMMANDS[name], _flags_of(name)):
        _drive(name, [opt], per_option, root, report)
    return report.failing(name)


def write_report(path=None, report: Report = REPORT):
    path = path or os.environ.get("JAXDRIVE_FUZZ_REPORT")
    if path:
        tmp = tempfile.NamedTemporaryFile("w", delete=False, dir=os.path.dirname(os.path.abspath(path)) or ".")
        json.dump(report.as_json(), tmp, indent=1)
        tmp.close()
        os.replace(tmp.name, path)
    return path


def format_failures(fails) -> str:
    lines = []
    for (cmd, flag, fam, cat), ex in sorted(fails.items()):
        lines.append(f"{cmd} {flag} [{fam}] {cat}: {ex[0]['detail']}  argv={ex[0]['argv']}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- params classes
@dataclass(frozen=True)
class ParamTarget:
    """A params constructor: ``target`` "module:attr" (a class or function); ``base`` "module:attr" of a zero-
    argument factory whose result's ``.replace(**kw)`` is fuzzed instead (params with derived arrays);
    ``method``: fuzz ``target().method(**kw)``; ``required``: fixed keyword arguments; ``fields``: the numeric
    keywords to fuzz (default: every keyword whose default is an int/float or a tuple of them)."""

    target: str
    base: str = ""
    method: str = ""
    required: dict = field(default_factory=dict)
    fields: tuple = ()


PARAM_TARGETS = {
    "VehicleParams": ParamTarget("jaxdrive.params:VehicleParams"),
    "TyreParams": ParamTarget("jaxdrive.params:TyreParams"),
    "ControllerParams": ParamTarget("jaxdrive.params:ControllerParams"),
    "road_tyre": ParamTarget("jaxdrive.params:road_tyre", required={"mu": 1.0}, fields=("mu",)),
    "SimConfig": ParamTarget("jaxdrive.sim:SimConfig"),
    "sim.make_params": ParamTarget("jaxdrive.sim:make_params"),
    "SimParams.replace": ParamTarget("jaxdrive.sim:SimParams", base="jaxdrive.sim:make_params"),
    "GridEnv": ParamTarget("jaxdrive.env:GridEnv"),
    "GridEnv.make_params": ParamTarget("jaxdrive.env:GridEnv", method="make_params"),
    "SimEnv": ParamTarget("jaxdrive.env:SimEnv", fields=("n_vehicles", "n_lanes")),
    "mdp.make_params": ParamTarget("jaxdrive.mdp:make_params", required={"weights": lambda: _style("overtaking")},
                                   fields=("tv_probs", "alpha", "gamma", "epsilon", "episode_len", "init_density",
                                           "kappa_period")),
    "tracking.RunConfig": ParamTarget("jaxdrive.tracking:RunConfig",
                                      required={"dt": 0.001, "sub_steps": 10, "record_every": 1, "n_records": 10},
                                      fields=("dt", "sub_steps", "record_every", "n_records", "window", "chunk")),
}
# (target label, field or "*", family) kept out of the default suite until fixed (survey 2026-12-15 10:50)
KNOWN_FAILING_PARAMS: set = set()  # every params target clear (2026-12-15: SimConfig periods, SimParams, road_tyre,
# make_params lane_width / probs, tracking.RunConfig fixed)


def _style(name):
    import numpy as np

    return np.asarray(resolve("jaxdrive.mdp:STYLES")[name], float)


def _required(t):
    return {k: v() if callable(v) else v for k, v in t.required.items()}


def resolve(spec):
    import importlib

    mod, attr = spec.split(":")
    try:
        return getattr(importlib.import_module(mod), attr)
    except (ImportError, AttributeError):
        return None


def _is_num(v):
    return isinstance(v, int | float) and not isinstance(v, bool)


def param_fields(t: ParamTarget):
    """{keyword: default} of the numeric keywords to fuzz, or None when the target does not exist."""
    import dataclasses
    import inspect

    obj = resolve(t.target)
    if obj is None:
        return None
    fn = getattr(obj, t.method) if t.method else obj
    if t.base:
        inst = _base_instance(t.base)
        items = {f.name: getattr(inst, f.name) for f in dataclasses.fields(inst)
                 if not f.metadata.get("static")}
    else:
        items = {k: p.default for k, p in inspect.signature(fn).parameters.items()
                 if p.default is not inspect.Parameter.empty}
    items.update(t.required)
    names = t.fields or tuple(k for k, v in items.items() if k not in t.required and (
        _is_num(v) or (isinstance(v, tuple) and v and all(_is_num(x) for x in v))))
    return {k: items.get(k) for k in names}


_BASES = {}


def _base_instance(spec):
    if spec not in _BASES:
        _BASES[spec] = resolve(spec)()
    return _BASES[spec]


def param_values(default):
    """{family: strategy} of bad values for a numeric keyword with this default."""
    import numpy as np

    scal = {
        "nonfinite": st.sampled_from([math.nan, math.inf, -math.inf, np.float32("nan"), np.array(math.inf)]),
        "huge": st.one_of(st.sampled_from([1e30, -1e30, 1e308, 10**30, -10**30]),
                          st.floats(min_value=1e20, max_value=1e300)),
        "type": st.sampled_from(["abc", "1.0", "", True, b"1", complex(1, 1), [1.0, "a"], {"a": 1}]
                                + ([] if default is None else [None])),
        "array_bad": st.sampled_from([np.array([math.nan]), np.array([1.0, math.inf]), np.array(["a"]),
                                      np.array([1e30])]),
    }
    if isinstance(default, tuple):
        n = len(default)

        def put(i, bad):
            v = list(default)
            v[i % n] = bad
            return tuple(v)

        return {
            "element_nonfinite": st.builds(put, st.integers(0, n - 1),
                                           st.sampled_from([math.nan, math.inf, -math.inf])),
            "element_type": st.builds(put, st.integers(0, n - 1), st.sampled_from(["abc", None, True])),
            "element_huge": st.builds(put, st.integers(0, n - 1), st.sampled_from([1e30, -1e30])),
            "length": st.sampled_from([(), default[:1], default + default[:1]]),
            "type": scal["type"],
        }
    return scal


def call_param(t: ParamTarget, kw):
    obj = resolve(t.target)
    if t.base:
        return _base_instance(t.base).replace(**kw)
    if t.method:
        return getattr(obj(), t.method)(**{**_required(t), **kw})
    return obj(**{**_required(t), **kw})


def classify_param(name, run):
    """'clear' if run() raises ParameterError naming ``name``; otherwise the failure category and detail."""
    from jaxdrive.errors import ParameterError

    try:
        run()
    except ParameterError as e:
        if re.search(r"(?<![A-Za-z0-9_])" + re.escape(name) + r"(?![A-Za-z0-9_])", f"{e.name} {e}"):
            return "clear", ""
        return "unnamed", f"ParameterError names {e.name!r}: {str(e)[:160]}"
    except Exception as e:
        tb = traceback.extract_tb(e.__traceback__)
        where = next((f"{fr.filename.split('/work/main/')[-1]}:{fr.lineno}" for fr in reversed(tb)
                      if "/jaxdrive/" in fr.filename or "/kernels/" in fr.filename), "?")
        return "traceback", f"{type(e).__name__}: {str(e)[:160]} [{where}]"
    return "accepted", "no error"


def _param_options(label):
    t = PARAM_TARGETS[label]
    flds = param_fields(t)
    if flds is None:
        raise LookupError(f"params target {t.target!r} does not exist")
    return [(k, fam, s) for k, d in flds.items() for fam, s in param_values(d).items()
            if RUN_ALL or not {(label, k, fam), (label, "*", fam)} & KNOWN_FAILING_PARAMS]


def _drive_params(label, options, n_examples, report):
    if not options:
        return
    t = PARAM_TARGETS[label]
    key = f"params:{label}"

    @settings(max_examples=n_examples, deadline=None, database=None, phases=[Phase.generate], derandomize=DERANDOMIZE,
              suppress_health_check=list(HealthCheck))
    @given(case=st.sampled_from(options).flatmap(lambda o: st.tuples(st.just(o[0]), st.just(o[1]), o[2])))
    def one(case):
        name, fam, value = case
        t0 = time.perf_counter()
        cat, detail = classify_param(name, lambda: call_param(t, {name: value}))
        c = Case(Flag(name, "param", name, 1, False), fam, [repr(value)[:80]], {})
        report.add(key, c, [label, name, repr(value)[:80]], Outcome(cat, None, "", "", detail,
                                                                    time.perf_counter() - t0))

    one()


def fuzz_params(label: str, n_examples: int, report: Report = REPORT):
    """Construct one params target with n_examples generated bad keyword values; returns its failures."""
    _drive_params(label, _param_options(label), n_examples, report)
    return report.failing(f"params:{label}")


def survey_params(label: str, per_option: int, report: Report = REPORT):
    """Inventory: per_option examples of every (field, family) of one params target; returns its failures."""
    for opt in _param_options(label):
        _drive_params(label, [opt], per_option, report)
    return report.failing(f"params:{label}")
