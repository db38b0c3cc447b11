"""The command line's table of which module registers each command (``btfrig.cli.COMMANDS``):
a command line naming a command imports only its module, so the table must say what the
modules register."""

from __future__ import annotations

import importlib
import subprocess
import sys

from btfrig import cli


def test_the_command_table_is_what_the_modules_register():
    registered = {}
    for name in cli.COMMAND_MODULES:
        parser = cli._Parser(prog="btfrig")
        sub = parser.add_subparsers(dest="command")
        importlib.import_module(name).register(sub)
        for command in sub.choices:
            assert command not in registered, f"{command} registered by {registered.get(command)} and {name}"
            registered[command] = name
    assert registered == cli.COMMANDS


def test_a_command_line_imports_only_its_commands_module():
    code = ("import sys\nfrom btfrig.cli import build_parser\n"
            "p = build_parser(['fit', 'x', '--method', 'pca-rf'])\n"
            "print(sorted(p._subparsers._group_actions[0].choices))\n"
            "print('btfrig.demo' in sys.modules, 'btfrig.rectify.scan' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    lines = out.stdout.splitlines()
    assert lines == ["['compare', 'fit', 'render', 'synth']", "False False"]
    every = sorted(cli.build_parser()._subparsers._group_actions[0].choices)
    assert every == sorted(cli.COMMANDS)
    # a command driving the rig builds every parser, as before
    assert sorted(cli.build_parser(["scan", "job.toml"])._subparsers._group_actions[0].choices) == every


def test_parsing_a_rig_command_line_imports_none_of_what_the_commands_run():
    """Every parser of a rig command line is built (as `btfrig scan` and `btfrig status` do) without
    importing the scanner, rectification, the demo, zarr, numpy, rich or the camera solver: each
    command module imports them when a command first uses them (about a second of CPU less for
    each `btfrig` process)."""
    code = ("import sys\nfrom btfrig.cli import build_parser\n"
            "p = build_parser(['status', 'x'])\n"
            "assert p.parse_args(['status', 'x']).handler.__module__ == 'btfrig.cli.pipeline'\n"
            "print(sorted(m for m in ('btfrig.demo', 'btfrig.scanning', 'btfrig.runtime', 'btfrig.rectify.scan',\n"
            "                         'btfrig.acquisition.executor', 'btfrig.formats.scan', 'zarr', 'numpy',\n"
            "                         'rich.console', 'btfrig.calibration.intrinsics')\n"
            "             if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.splitlines() == ["[]"]
