"""The ``btfrig`` command line. Each subcommand lives in a module of ``btfrig.commands`` that
exposes ``register(subparsers)``; the handler it sets returns the process exit code."""

from __future__ import annotations

import argparse
import importlib
import sys

from btfrig import __version__

# One module per group of subcommands; each defines register(subparsers).
COMMAND_MODULES = [
    "btfrig.commands.sim",
    "btfrig.commands.models",
    "btfrig.commands.devices",
    "btfrig.commands.pipeline",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="btfrig", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"btfrig {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "handler", None):
        parser.print_help()
        return 2
    return int(args.handler(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
