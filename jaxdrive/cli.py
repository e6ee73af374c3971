"""`jaxdrive` command line: one subcommand per workflow, each in its own module under jaxdrive.commands.

A command module defines ``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``;
heavy imports (jax, kernels) happen inside ``run`` so ``--help`` is instant.
"""

from __future__ import annotations

import argparse
import importlib
import sys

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
    from jaxdrive import __version__

    p.add_argument("--version", action="version", version=f"jaxdrive {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name, modname in COMMANDS.items():
        try:
            mod = importlib.import_module(modname)
        except ModuleNotFoundError as e:
            if e.name == modname:
                continue
            raise
        sp = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(sp)
        sp.set_defaults(_run=mod.run, _name=name)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except (ParameterError, UsageError) as e:
        print(f"jaxdrive {args._name}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"jaxdrive {args._name}: interrupted (results already written are complete)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
