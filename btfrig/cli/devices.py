"""``btfrig devices CONFIG``: connect, identify and home every device of a rig, print what was found.

Ports set to ``"sim"`` in the config get emulators on pseudo-terminals (the same drivers then talk
to them over the same byte protocols). Exit codes: 0 all devices found and homed, 1 a device
failed (the message names device, port and bytes; the rig is left safe), 2 a bad config file.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time

from rich.console import Console
from rich.table import Table

from btfrig.cli import print_json
from btfrig.cli.args import positive_float


def register(subparsers) -> None:
    p = subparsers.add_parser("devices", help="connect, identify and home every device of a rig",
                              description=__doc__.splitlines()[0])
    p.add_argument("config", help="rig config file (configs/*-rig.toml)")
    p.add_argument("--no-home", action="store_true", help="identify only, do not home")
    p.add_argument("--json", action="store_true", help="one JSON document on stdout (tables go to stderr)")
    p.add_argument("--time-scale", type=positive_float(1e4), default=10.0,
                   help="emulated seconds per wall second for 'sim' ports (default 10)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from btfrig.rig.config import load_rig_config
    from btfrig.rig.errors import DeviceError
    from btfrig.rig.hardware import DeviceRig

    console = Console(stderr=bool(getattr(args, "json", False)))
    cfg = load_rig_config(args.config)
    report: dict = {"rig": cfg.name, "config": str(args.config)}
    sims = [s for s in ("gantry", "servos") if getattr(cfg, s) is not None and getattr(cfg, s).port == "sim"]
    if cfg.light_controller.port == "sim":
        sims.append("light_controller")
    with contextlib.ExitStack() as stack:
        if sims:
            from btfrig.sim.emulators import start_emulators

            emu = stack.enter_context(start_emulators(cfg, time_scale=args.time_scale))
            cfg = emu.config
            console.print(f"emulated: {', '.join(sims)} (time scale {args.time_scale:g})")
        camera = None
        if cfg.camera.backend == "gphoto2":
            from btfrig.rig.gphoto import GphotoCamera

            camera = GphotoCamera(cfg.camera.model)
        rig = DeviceRig(cfg, camera=camera)
        t0 = time.monotonic()
        try:
            with rig:
                table = Table(title=f"{cfg.name}: devices")
                table.add_column("device")
                table.add_column("found")
                for k, v in rig.found.items():
                    table.add_row(k, v)
                if camera is None:
                    table.add_row("camera", f"backend {cfg.camera.backend!r} (provided by the acquisition stack)")
                console.print(table)
                pos = rig.positions() if args.no_home else rig.home()
                ptab = Table(title="homed" if not args.no_home else "positions")
                ptab.add_column("joint")
                ptab.add_column("position", justify="right")
                ptab.add_column("limits")
                for j, spec in rig.kin.specs.items():
                    unit = getattr(spec, "units", "deg")
                    ptab.add_row(j, f"{pos[j]:.3f} {unit}", f"[{spec.min:g}, {spec.max:g}]")
                console.print(ptab)
                report.update(found=dict(rig.found), homed=not args.no_home,
                              positions={j: float(v) for j, v in pos.items()})
        except DeviceError as exc:
            console.print(f"[red]device error:[/red] {exc}", highlight=False)
            console.print("rig left safe: lights off, motion stopped")
            if args.json:
                print_json({**report, "ok": False, "error": str(exc)})
            return 1
        console.print(f"all devices ready in {time.monotonic() - t0:.2f} s")
    if args.json:
        print_json({**report, "ok": True, "seconds": round(time.monotonic() - t0, 3)})
    return 0
