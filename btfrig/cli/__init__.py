"""The ``btfrig`` command line. Each group of subcommands lives in a module of ``btfrig.cli`` that
exposes ``register(subparsers)``; the handler it sets returns the process exit code.

Errors: every error btfrig raises on purpose derives from :class:`btfrig.core.errors.BtfrigError`
and carries its exit code; :func:`main` maps exactly those (one line on stderr). Ctrl-C is 130.
Anything else is a bug: its traceback goes to stderr and the exit code is 70, never "bad input".
With ``--json`` a command prints one JSON document on stdout and nothing else; progress bars,
notes and errors go to stderr.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import traceback

from btfrig import __version__
from btfrig.core.errors import EXIT_CODES, EXIT_INTERNAL, EXIT_INTERRUPTED, EXIT_USAGE, BtfrigError

# One module per group of subcommands; each defines register(subparsers).
COMMAND_MODULES = [
    "btfrig.cli.sim",
    "btfrig.cli.models",
    "btfrig.cli.devices",
    "btfrig.cli.pipeline",
]


def err(msg: str) -> None:
    """One message for the operator, on stderr."""
    print(f"btfrig: {msg}", file=sys.stderr)


def build_parser() -> argparse.ArgumentParser:
    epilog = "exit codes: " + "; ".join(f"{code} {what}" for code, what in EXIT_CODES.items())
    parser = argparse.ArgumentParser(prog="btfrig", description="control, acquisition and processing for a BTF "
                                     "measurement rig", epilog=epilog)
    parser.add_argument("--version", action="version", version=f"btfrig {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "handler", None):
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    try:
        return int(args.handler(args) or 0)
    except BtfrigError as exc:
        err(str(exc))
        return exc.exit_code
    except KeyboardInterrupt:
        err("interrupted")
        return EXIT_INTERRUPTED
    except Exception as exc:  # noqa: BLE001 - a bug: say so, with the traceback
        traceback.print_exc(file=sys.stderr)
        err(f"internal error ({type(exc).__name__}: {exc}); this is a bug in btfrig, not bad input")
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
