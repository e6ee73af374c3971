"""`jaxdrive` command line: one subcommand per workflow, each in its own module under jaxdrive.commands.

A command module defines ``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``;
``build_parser`` imports the command modules by name (COMMANDS), so a command whose module is not installed
is left out of the parser.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import os
import sys

from jaxdrive import __version__
from jaxdrive.cache import enable_compilation_cache  # noqa: F401  (re-exported: cli.enable_compilation_cache)
from jaxdrive.errors import ParameterError, UsageError

COMMANDS = {
    "plan": "jaxdrive.commands.plan",
    "track": "jaxdrive.commands.track",
    "train": "jaxdrive.commands.train",
    "solve": "jaxdrive.commands.solve",
    "simulate": "jaxdrive.commands.simulate",
    "sweep": "jaxdrive.commands.sweep",
    "safety": "jaxdrive.commands.safety",
    "tune": "jaxdrive.commands.tune",
    "demo": "jaxdrive.commands.demo",
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="jaxdrive",
        description="JAX-accelerated highway traffic: planning, control, Q-learning and simulation.",
    )
    p.add_argument("--version", action="version", version=f"jaxdrive {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name, modname in COMMANDS.items():
        try:
            mod = importlib.import_module(modname)
        except ModuleNotFoundError as e:
            if e.name == modname:
                continue
            raise
        sp = sub.add_parser(name, help=mod.HELP.replace("%", "%%"), description=mod.HELP)  # help is %-formatted
        mod.add_arguments(sp)
        sp.set_defaults(_run=mod.run, _name=name)
    return p


EXIT_PIPE = 141  # 128 + SIGPIPE: what a shell reports for a writer whose reader went away (`| head`)
EXIT_IO = 74  # EX_IOERR (sysexits.h): standard output could not be written (e.g. `> /dev/full`)


def _detach_stdout():
    """Point fd 1 at /dev/null so the interpreter's final flush cannot fail again (Python docs, 'Note on
    SIGPIPE'); a no-op when stdout is not a real file (pytest capture, StringIO)."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, fd)
    os.close(devnull)


class StdoutWriteError(OSError):
    """A write to standard output failed (reader gone: EPIPE; device full: ENOSPC); raised by _StdoutGuard."""


class _StdoutGuard:
    """sys.stdout during a command: tags failed writes/flushes so main can tell them from other OS errors."""

    def __init__(self, stream):
        self._stream = stream
        self.error = None  # the first failure, kept: argparse swallows OSError from its writes

    def _fail(self, e):
        self.error = self.error or StdoutWriteError(e.errno, e.strerror)
        raise self.error from e

    def write(self, s):
        try:
            return self._stream.write(s)
        except OSError as e:
            self._fail(e)

    def flush(self):
        try:
            return self._stream.flush()
        except OSError as e:
            self._fail(e)

    def __getattr__(self, name):
        return getattr(self._stream, name)


def main(argv=None) -> int:
    name = "jaxdrive"
    stdout = sys.stdout
    sys.stdout = guard = _StdoutGuard(stdout)
    try:
        parser = build_parser()
        try:
            args = parser.parse_args(argv)
        except SystemExit:  # --help/--version/usage error: argparse ignores failed writes, the guard does not
            sys.stdout.flush()
            if guard.error is not None:
                raise guard.error from None
            raise
        if not getattr(args, "_run", None):
            parser.print_help()
            sys.stdout.flush()
            return 2
        name = f"jaxdrive {args._name}"
        if argv is None:  # a real command-line run (not an in-process call from Python or the tests)
            enable_compilation_cache()
        try:
            rc = int(args._run(args) or 0)
        except (ParameterError, UsageError) as e:
            print(f"{name}: error: {e}", file=sys.stderr)
            rc = 2
        sys.stdout.flush()
        return rc
    except KeyboardInterrupt:
        print(f"{name}: interrupted (results already written are complete)", file=sys.stderr)
        return 130
    except StdoutWriteError as e:  # only failed writes to stdout: any other OSError keeps its traceback
        sys.stdout = stdout
        _detach_stdout()
        if e.errno == errno.EPIPE:
            return EXIT_PIPE  # the reader has what it wanted: no message
        print(f"{name}: error: cannot write to standard output: {e.strerror}", file=sys.stderr)
        return EXIT_IO
    finally:
        sys.stdout = stdout


if __name__ == "__main__":
    sys.exit(main())
