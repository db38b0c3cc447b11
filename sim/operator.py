"""The simulated rig's operator: a prompt (:mod:`btfrig.rig.operator`) confirmed by the scene.

A capture on the simulated rig renders the scene it was started with; a calibration starts each
capture with its target already in that scene (:meth:`btfrig.sim.scene.Scene.for_target`), a scan
with its sample. So "the simulator placed it" is a fact to check, not a guess: a prompt is
confirmed when the scene holds what it asks for, and refused (a bug in the plan) when it does
not. A prompt the simulator has nothing for returns None: a person must (a manual joint's setting
is the simulated operator's: :mod:`btfrig.sim.emulators.manual`). A scene nobody attends
(``attended = false``) confirms nothing itself: every prompt waits for a person, as on a real rig."""

from __future__ import annotations

from btfrig.rig.operator import Confirmation, Prompt
from btfrig.sim.scene import Scene


class SimulatedPromptMismatch(RuntimeError):
    """A plan asked the simulator for something its scene does not hold (a bug, not an input)."""


def _dark(scene: Scene) -> bool:
    t = scene.target
    return t is not None and t.kind == "flat-field" and float(t.radiance) == 0.0


def perform_in_scene(scene: Scene, prompt: Prompt) -> Confirmation | None:
    """Confirmation of ``prompt`` by ``scene`` (module docstring); None when nobody attends the
    simulated rig (``scene.attended`` false: a person must confirm, as on a real rig)."""
    if not scene.attended:
        return None
    have = scene.target.kind if scene.target is not None else None
    if prompt.kind == "place_target":
        if have != prompt.target or _dark(scene):
            raise SimulatedPromptMismatch(f"prompt {prompt.key!r} asks for the {prompt.target} target, but the "
                                          f"simulated scene holds {have or 'the sample'}"
                                          + (" behind a capped lens" if _dark(scene) else ""))
        return Confirmation(prompt.key, "rig", "simulator", note=f"the simulated scene holds the {have} target")
    if prompt.kind == "cap_lens":
        if not _dark(scene):
            raise SimulatedPromptMismatch(f"prompt {prompt.key!r} caps the lens, but the simulated scene is not dark")
        return Confirmation(prompt.key, "rig", "simulator", note="the simulated lens is capped (a dark scene)")
    if prompt.kind == "uncap_lens":
        if _dark(scene):
            raise SimulatedPromptMismatch(f"prompt {prompt.key!r} uncaps the lens, but the simulated scene is dark")
        return Confirmation(prompt.key, "rig", "simulator", note="the simulated lens is open")
    if prompt.kind == "change_sample":
        if have is not None or (prompt.target is not None and prompt.target != scene.name):
            raise SimulatedPromptMismatch(f"prompt {prompt.key!r} asks for the sample {prompt.target!r}, but the "
                                          f"simulated scene is {scene.name!r}" + (f" with the {have} target" if have else ""))
        return Confirmation(prompt.key, "rig", "simulator", note=f"the simulated scene holds the sample {scene.name!r}")
    return None
