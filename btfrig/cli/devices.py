"""``btfrig devices CONFIG``: connect, identify and home every device of a rig, print what was found.

Ports set to ``"sim"`` in the config get emulators on pseudo-terminals (the same drivers then talk
to them over the same byte protocols). At connect the drivers compare the controllers' settings
(GRBL ``$$``, the DYNAMIXEL control table) with the config; ``--apply-settings`` writes the
config's values (after a confirmation; every write is appended to a log next to the config).
``--recover`` reboots servos in hardware error before homing. Exit codes: 0 all devices found
and homed, 1 a device failed or disagrees with the config (the message names device, port, both
values; the rig is left safe), 2 a bad config file or a refused confirmation.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from btfrig.cli import print_json
from btfrig.cli.args import positive_float

if TYPE_CHECKING:      # rich is imported by the commands that print with it
    from rich.console import Console


def register(subparsers) -> None:
    p = subparsers.add_parser("devices", help="connect, identify and home every device of a rig",
                              description=__doc__.splitlines()[0])
    p.add_argument("config", help="rig config file (configs/*-rig.toml)")
    p.add_argument("--no-home", action="store_true", help="identify only, do not home")
    p.add_argument("--json", action="store_true", help="one JSON document on stdout (tables go to stderr)")
    p.add_argument("--apply-settings", action="store_true",
                   help="write the config's values to controllers whose settings differ (asks first)")
    p.add_argument("--yes", action="store_true", help="with --apply-settings: do not ask")
    p.add_argument("--settings-log", type=Path, default=None,
                   help="where --apply-settings logs its writes (default: CONFIG.settings-log.jsonl)")
    p.add_argument("--recover", action="store_true",
                   help="reboot servos in hardware error (REBOOT), then home")
    p.add_argument("--time-scale", type=positive_float(1e4), default=10.0,
                   help="emulated seconds per wall second for 'sim' ports (default 10)")
    p.set_defaults(handler=run, on_interrupt="interrupted; the rig was made safe (lights off, motion stopped)")


def _settings_changes(cfg, console: Console, camera=None) -> tuple[list, list]:
    """Open the controllers (and a camera that has settings: pylon) with the checks off; return
    (open drivers, [(device, driver, rows)])."""
    from btfrig.rig.dynamixel import DxlBus, DxlServo
    from btfrig.rig.grbl import GrblGantry

    opened, changes = [], []
    if camera is not None and hasattr(camera, "apply_settings"):
        opened.append(camera)
        camera.connect(check_settings=False)
        changes.append((f"camera Basler {camera.model} on {camera.port}", camera, camera.settings_mismatches()))
    if cfg.gantry is not None:
        g = GrblGantry(cfg.gantry)
        opened.append(g)
        g.connect(check_settings=False)
        rows = [(f"${n}", what, have, want, src) for n, what, have, want, src in g.settings_mismatches()]
        changes.append((f"gantry (GRBL {g.version}) on {g.port}", g, rows))
    if cfg.servos is not None:
        bus = DxlBus(cfg.servos)
        opened.append(bus)
        bus.open()
        for spec in cfg.servos.servos:
            s = DxlServo(bus, spec)
            s.connect(check_settings=False)
            s.torque_off()
            rows = [(f"address {a}", what, have, want, src) for a, what, have, want, src in s.settings_mismatches()]
            changes.append((f"{s.name} on {bus.port}", s, rows))
    return opened, changes


def apply_settings(cfg, config_path: Path, console: Console, yes: bool, log_path: Path | None,
                   camera=None) -> int | None:
    """The ``--apply-settings`` step; returns an exit code to stop with, or None to go on."""
    from rich.prompt import Confirm
    from rich.table import Table

    from btfrig.rig.errors import DeviceError

    opened = []
    try:
        opened, changes = _settings_changes(cfg, console, camera)
        todo = [(dev, drv, rows) for dev, drv, rows in changes if rows]
        if not todo:
            console.print("controller settings already match the config")
            return None
        table = Table(title="settings to write")
        for col in ("device", "setting", "what", "controller", "config", "from"):
            table.add_column(col)
        for dev, _, rows in todo:
            for key, what, have, want, src in rows:
                table.add_row(dev, key, what, "missing" if have is None else f"{have:g}" if isinstance(have, float) else str(have),
                              f"{want:g}" if isinstance(want, float) else str(want), src)
        console.print(table)
        if not yes:
            if not sys.stdin.isatty():
                console.print("[red]--apply-settings writes controller EEPROM: confirm on a terminal or pass --yes[/red]")
                return 2
            if not Confirm.ask(f"write {sum(len(r) for _, _, r in todo)} setting(s)?", console=console, default=False):
                console.print("nothing written")
                return 2
        log_path = log_path or config_path.with_name(config_path.name + ".settings-log.jsonl")
        with open(log_path, "a", encoding="utf-8") as log:
            for dev, drv, _ in todo:
                for key, old, new in drv.apply_settings():
                    rec = {"time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "config": str(config_path), "device": dev,
                           "setting": key, "old": old, "new": new}
                    log.write(json.dumps(rec) + "\n")
                    log.flush()
                    console.print(f"wrote {dev}: {key} {old} -> {new}", highlight=False)
        console.print(f"logged to {log_path}")
        return None
    except DeviceError as exc:
        console.print(f"[red]device error:[/red] {exc}", highlight=False)
        return 1
    finally:
        for d in opened:
            with contextlib.suppress(Exception):
                d.close()


def camera_timing_text(figures: dict) -> str:
    """The camera's own timing figures and the job ``[timing]`` lines they give (readout,
    transfer, trigger delay); a figure the camera does not report is said to be missing."""
    lines = ["camera timing, as the camera reports it:"]
    for key, what in (("readout_s", "readout"), ("transfer_s", "transfer"), ("trigger_delay_s", "trigger delay"),
                      ("frame_period_s", "frame period (free-running)")):
        if key in figures:
            lines.append(f"  {what:28s} {figures[key] * 1e3:9.3f} ms  ({figures[key.replace('_s', '_from')]})")
        else:
            lines.append(f"  {what:28s}   not reported (measure it: the scan logs frame_times)")
    tim = {"readout_s": figures.get("readout_s"), "transfer_s": figures.get("transfer_s"),
           "trigger_s": figures.get("trigger_delay_s")}
    lines.append("  job [timing] from these: " + ", ".join(f"{k} = {v:.4f}" for k, v in tim.items() if v is not None))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from btfrig.rig.config import load_rig_config
    from btfrig.rig.errors import DeviceError
    from btfrig.rig.hardware import DeviceRig

    console = Console(soft_wrap=True, stderr=bool(getattr(args, "json", False)))
    cfg = load_rig_config(args.config)
    report: dict = {"rig": cfg.name, "config": str(args.config)}
    sims = [s for s in ("gantry", "servos") if getattr(cfg, s) is not None and getattr(cfg, s).port == "sim"]
    if cfg.light_controller.port == "sim":
        sims.append("light_controller")
    settle_wait = None
    with contextlib.ExitStack() as stack:
        if sims:
            from btfrig.sim.emulators import start_emulators

            emu = stack.enter_context(start_emulators(cfg, time_scale=args.time_scale))
            cfg, settle_wait = emu.config, emu.waits
            console.print(f"emulated: {', '.join(sims)} (time scale {args.time_scale:g})")
        camera, camera_problem = None, None
        if cfg.camera.backend != "sim":
            from btfrig.runtime import rig_camera

            # an emulated pylon camera without a scene shows the emulator's test image
            try:
                camera = stack.enter_context(rig_camera(cfg, emu if sims else None, None, need_scene=False,
                                                        where=str(args.config), config_name=str(args.config)))
            except (DeviceError, OSError, ImportError) as exc:
                camera_problem = f"{type(exc).__name__}: {exc}" if isinstance(exc, ImportError) else str(exc)
        if args.apply_settings:
            code = apply_settings(cfg, Path(args.config), console, args.yes, args.settings_log, camera)
            if code is not None:
                if args.json:
                    print_json({**report, "ok": False, "error": "settings not applied"})
                return code
        from btfrig.rig.motion import WallClock
        from btfrig.rig.pylon import wire_trigger
        from btfrig.rig.session import opened, rig_session

        def device_rig():
            rig = DeviceRig(cfg, camera=camera, settle_wait=settle_wait or WallClock())
            wire_trigger(camera, rig)
            return opened(rig)

        t0 = time.monotonic()
        # every device on its own first: one look names every problem, not only the first
        found = DeviceRig(cfg, camera=camera, settle_wait=settle_wait or WallClock()).probe(recover=args.recover)
        if camera_problem is not None:
            found.append(("camera", "", camera_problem))
        problems = [(d, why) for d, _, why in found if why]
        if problems:
            table = Table(title=f"{cfg.name}: devices")
            for col in ("device", "found", "problem"):
                table.add_column(col)
            for d, what, why in found:
                table.add_row(d, what or "-", f"[red]{why}[/red]" if why else "ok")
            console.print(table)
            for d, why in problems:          # whole, unwrapped: what to copy, what to do
                console.print(f"[red]device error:[/red] {d}: {why}", highlight=False, soft_wrap=True)
            console.print(f"[red]{len(problems)} of {len(found)} devices have a problem[/red]; nothing was moved, "
                          "every light is off (rig left safe)", highlight=False)
            if args.json:
                print_json({**report, "ok": False, "error": "; ".join(f"{d}: {why}" for d, why in problems),
                            "devices": [{"device": d, "found": what or None, "problem": why} for d, what, why in found]})
            return 1
        try:
            # connected (rebooting servos in error with --recover), homed below unless --no-home;
            # made safe and closed however the block ends
            with rig_session(device_rig, home=False, connect_kwargs={"recover": args.recover}) as rig:
                table = Table(title=f"{cfg.name}: devices")
                table.add_column("device")
                table.add_column("found")
                probed = {d: what for d, what, _ in found}
                for k, v in rig.found.items():
                    said = probed.get(k) or ""      # what the probe did first (a servo rebooted by --recover)
                    if "; rebooted to clear" in said and "rebooted" not in v:
                        v += said[said.index("; rebooted to clear"):]
                    table.add_row(k, v)
                if camera is None:
                    table.add_row("camera", f"backend {cfg.camera.backend!r} (provided by the acquisition stack)")
                console.print(table)
                figures = getattr(camera, "figures", None)
                if figures is not None:
                    console.print(camera_timing_text(figures), highlight=False)
                    report["camera_timing"] = figures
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
