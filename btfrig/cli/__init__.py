"""The ``btfrig`` command line. Each group of subcommands lives in a module of ``btfrig.cli`` that
exposes ``register(subparsers)``; the handler it sets returns the process exit code.

Errors: every error btfrig raises on purpose derives from :class:`btfrig.core.errors.BtfrigError`
and carries its exit code; :func:`main` maps exactly those (one line on stderr). A write that
fails because the disk, the quota or the file size limit is full (ENOSPC, EDQUOT, EFBIG) is 4,
wherever it happens. Ctrl-C and SIGTERM are 130 at any moment from the first line of
:func:`main` on (start-up included): the first signal raises KeyboardInterrupt, which unwinds
through the rig's make-safe paths; further signals while that happens are noted, not raised, so
making the rig safe is not itself interrupted. Anything else is a bug: its traceback goes to
stderr and the exit code is 70, never "bad input". With ``--json`` a command prints one strict
JSON document on stdout (:func:`print_json`: no NaN or Infinity) and nothing else; progress
bars, notes and errors go to stderr, and a command that fails prints, instead of its document,
``{"error": MESSAGE, "exit_code": CODE}`` (usage errors of the command line included).
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import signal
import sys
import threading
import traceback

from btfrig import __version__
from btfrig.core.errors import (
    EXIT_CODES,
    EXIT_INTERNAL,
    EXIT_INTERRUPTED,
    EXIT_NO_SPACE,
    EXIT_PIPE,
    EXIT_USAGE,
    BtfrigError,
)

# One module per group of subcommands; each defines register(subparsers).
COMMAND_MODULES = [
    "btfrig.cli.sim",
    "btfrig.cli.models",
    "btfrig.cli.devices",
    "btfrig.cli.pipeline",
    "btfrig.cli.scale",
    "btfrig.cli.interop",
    "btfrig.cli.calibrate",
    "btfrig.cli.tradeoff",
    "btfrig.cli.notify",
    "btfrig.cli.operations",
    "btfrig.cli.queue",
]


#: What the running command has printed: whether its JSON document went out, and its last error
#: (a handler that reports an error itself and returns its exit code still gets, with ``--json``,
#: the error document on stdout).
_OUTPUT = {"document": False, "error": None}


def err(msg: str) -> None:
    """One message for the operator, on stderr."""
    _OUTPUT["error"] = msg
    print(f"btfrig: {msg}", file=sys.stderr)


def _strict(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _strict(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_strict(v) for v in value]
    return value


def print_json(doc) -> None:
    """One strict JSON document on stdout: a non-finite number (an unknown ETA, an unreachable
    step's infinite time) is written as null, since strict JSON readers refuse NaN and Infinity."""
    _OUTPUT["document"] = True
    print(json.dumps(_strict(doc), indent=2, allow_nan=False))


def _importing(frame) -> bool:
    """Whether the interrupted code runs inside an import (a frame of importlib's bootstrap)."""
    while frame is not None:
        if frame.f_code.co_filename.startswith("<frozen importlib._bootstrap"):
            return True
        frame = frame.f_back
    return False


class _Signals:
    """SIGINT and SIGTERM as KeyboardInterrupt, once: later signals while the first one unwinds
    (lights off, motion stopped, temp files removed) are reported on stderr and otherwise ignored.

    A signal that arrives while a module is being imported is held until the import is over
    (re-sent to this process every few milliseconds until it lands outside one): an exception
    raised inside an import leaves that module half-initialised, and an extension module such as
    numpy then fails later with an error that is not the interrupt (``PyCapsule_Import could not
    import module "datetime"``), which would end the program as a bug (exit 70) instead of 130."""

    RESEND_S = 0.005

    def __init__(self):
        self.received: list[int] = []
        self._resend: threading.Timer | None = None

    def _resend_later(self, signum: int) -> None:
        if self._resend is not None and self._resend.is_alive():
            return

        def resend():
            self._resend = None
            try:
                os.kill(os.getpid(), signum)
            except OSError:
                pass

        self._resend = threading.Timer(self.RESEND_S, resend)
        self._resend.daemon = True
        self._resend.start()

    def handler(self, signum, frame):
        if not self.received and _importing(frame):
            self._resend_later(signum)
            return
        self.received.append(signum)
        if len(self.received) == 1:
            raise KeyboardInterrupt
        try:
            err(f"signal {signum} again: still stopping safely, please wait")
        except (OSError, ValueError):     # stderr closed
            pass

    def install(self) -> dict:
        """Install the handlers (main thread only); returns the previous ones to restore."""
        if threading.current_thread() is not threading.main_thread():
            return {}
        return {sig: signal.signal(sig, self.handler) for sig in (signal.SIGINT, signal.SIGTERM)}


class _UsageExit(SystemExit):
    """argparse's usage error (exit 2), with its message kept for the ``--json`` error document."""

    def __init__(self, message: str):
        super().__init__(EXIT_USAGE)
        self.message = message


class _Parser(argparse.ArgumentParser):
    """argparse, whose usage errors keep their message (:class:`_UsageExit`); the subcommands'
    parsers are of the same class."""

    def error(self, message):
        self.print_usage(sys.stderr)
        msg = f"{self.prog}: error: {message}"
        print(msg, file=sys.stderr)
        raise _UsageExit(msg)


def _wants_json(args, argv) -> bool:
    if args is not None:
        return bool(getattr(args, "json", False))
    return "--json" in (sys.argv[1:] if argv is None else argv)


def error_document(message: str, code: int) -> None:
    """With ``--json``, an error is also one JSON document on stdout: ``{"error": ..., "exit_code": ...}``."""
    print_json({"error": message, "exit_code": code})


#: The module of ``COMMAND_MODULES`` that registers each command (tests/workflow/test_cli_commands.py
#: checks it against what the modules register): a command line naming an offline one imports
#: only its module (``btfrig fit`` does not import the demo, the scanner and rectification).
COMMANDS = {
    "sim": "btfrig.cli.sim",
    **dict.fromkeys(("compare", "fit", "render", "synth"), "btfrig.cli.models"),
    "devices": "btfrig.cli.devices",
    **dict.fromkeys(("demo", "plan", "rectify", "report", "scan", "status", "verify"), "btfrig.cli.pipeline"),
    "rechunk": "btfrig.cli.scale",
    **dict.fromkeys(("export", "import"), "btfrig.cli.interop"),
    "calibrate": "btfrig.cli.calibrate",
    **dict.fromkeys(("compare-rigs", "tradeoff"), "btfrig.cli.tradeoff"),
    "notify": "btfrig.cli.notify",
    **dict.fromkeys(("confirm", "continue", "pause", "watch"), "btfrig.cli.operations"),
    "queue": "btfrig.cli.queue",
}


#: The modules whose commands never drive the rig (offline: models, stores, imports): a command
#: line naming one of their commands builds only that module's parser. The others (scan,
#: calibrate, devices, ...) build every parser, as before: their start-up, and the moments at which
#: an interrupt lands during it, stay as tested (tests/workflow/test_signals.py).
OFFLINE_MODULES = ("btfrig.cli.models", "btfrig.cli.scale", "btfrig.cli.interop")


def _command_of(argv: list[str] | None) -> str | None:
    """The command a command line names (its first word), when it is an offline command."""
    if not argv or COMMANDS.get(argv[0]) not in OFFLINE_MODULES:
        return None
    return argv[0]


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser of every command, or (``argv`` naming an offline command first,
    :data:`OFFLINE_MODULES`) of the commands of the one module registering it."""
    epilog = "exit codes: " + "; ".join(f"{code} {what}" for code, what in EXIT_CODES.items())
    parser = _Parser(prog="btfrig", description="control, acquisition and processing for a BTF "
                                     "measurement rig", epilog=epilog)
    parser.add_argument("--version", action="version", version=f"btfrig {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    command = _command_of(argv)
    for name in [COMMANDS[command]] if command else COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    from btfrig.cli.args import standard_help

    standard_help(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    signals = _Signals()
    previous = signals.install()
    try:
        return _run(argv)
    finally:
        for sig, handler in previous.items():       # in-process callers (tests) get theirs back
            signal.signal(sig, handler if handler is not None else signal.SIG_DFL)


def program() -> None:
    """The ``btfrig`` program (console script, ``python -m btfrig.cli``): :func:`main`, then exit
    with its code.

    An interrupted run leaves with 130 through ``os._exit`` after the atexit handlers and a flush:
    CPython ends a process whose KeyboardInterrupt once passed out of an ``exec`` of source text
    (dataclass and namedtuple creation do that while modules import) by killing itself with SIGINT
    at exit, even when the program caught the interrupt and made everything safe."""
    code = main()
    if code == EXIT_INTERRUPTED:
        import atexit

        atexit._run_exitfuncs()
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(code)
    sys.exit(code)


def interrupted_note(args) -> str:
    """What an interrupt left behind, for the command ``args`` ran: the command's own words
    (``set_defaults(on_interrupt=...)``, a string or a function of ``args``), else a plain note."""
    note = getattr(args, "on_interrupt", None)
    if callable(note):
        note = note(args)
    return note or "interrupted"


def _run(argv: list[str] | None) -> int:
    args = None
    _OUTPUT.update(document=False, error=None)
    try:
        parser = build_parser(sys.argv[1:] if argv is None else list(argv))
        try:
            args = parser.parse_args(argv)
        except _UsageExit as exc:
            if _wants_json(None, argv):
                error_document(exc.message, EXIT_USAGE)
            raise
        if not getattr(args, "handler", None):
            parser.print_help(sys.stderr)
            return EXIT_USAGE
        code = int(args.handler(args) or 0)
        if code and _wants_json(args, argv) and not _OUTPUT["document"]:
            error_document(_OUTPUT["error"] or EXIT_CODES.get(code, f"exit code {code}"), code)
        return code
    except BtfrigError as exc:
        return _fail(args, argv, str(exc), exc.exit_code)
    except KeyboardInterrupt:
        msg = "interrupted during start-up; nothing was changed" if args is None else interrupted_note(args)
        return _fail(args, argv, msg, EXIT_INTERRUPTED)
    except BrokenPipeError:
        # the reader of stdout went away (`btfrig status --json | head`): not a bug; nothing more to say
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return EXIT_PIPE
    except OSError as exc:
        from btfrig.core.io import is_no_space, no_space_error

        if not is_no_space(exc):
            traceback.print_exc(file=sys.stderr)
            return _fail(args, argv, f"internal error ({type(exc).__name__}: {exc}); this is a bug in btfrig, not bad "
                         "input", EXIT_INTERNAL)
        return _fail(args, argv, str(no_space_error(exc)), EXIT_NO_SPACE)
    except Exception as exc:  # noqa: BLE001 - a bug: say so, with the traceback
        traceback.print_exc(file=sys.stderr)
        return _fail(args, argv, f"internal error ({type(exc).__name__}: {exc}); this is a bug in btfrig, not bad input",
                     EXIT_INTERNAL)


def _fail(args, argv, message: str, code: int) -> int:
    """Report an error: one line on stderr; with ``--json`` also the error document on stdout
    (unless the command printed its own document, which then says what went wrong)."""
    err(message)
    if _wants_json(args, argv) and not _OUTPUT["document"]:
        try:
            error_document(message, code)
        except (OSError, ValueError):      # stdout closed
            pass
    return code


if __name__ == "__main__":
    sys.exit(main())
