"""The manual joints of a simulated rig (``driver = "manual"``): their emulated readings, and the
simulated person who sets them.

A manual joint has no controller: on a real rig a person moves it when the capture engine's prompt
asks (:mod:`btfrig.rig.manual`), and confirms with Enter or ``btfrig confirm DIR``; a sensor on
the joint, where it has one, reads where it really is. Here the emulated reading is that sensor
(what the simulated camera renders from, and what the engine checks a confirmation against:
:meth:`reading`). Who sets it depends on the scene's ``attended``:

* attended (a person at the rig, the default): asked a setting (:meth:`perform`), the simulated
  operator sets the reading and confirms at once (``"how": "rig"``, ``"by": "simulator"``);
* not attended (a night nobody watches): :meth:`perform` returns None, so the prompt goes to a
  person through the engine's prompter, and when that person confirms
  (:meth:`person_confirmed`) the reading becomes what they were asked for: the confirmation
  stands for the hand that set it.

A setting lands exactly on the value asked for, except the next ``misses[joint]`` ones, which
land that far off their mark (a detent missed: what the engine's check of the reading catches);
the scatter of every joint's landing is the scene's ``positioning_error`` (:func:`sim.effects.perturb_joints`).
``requests`` keeps every setting made, in order (what a person was told).
"""

from __future__ import annotations

import threading

from btfrig.rig.operator import Confirmation, Prompt


class SimulatedOperator:
    """Emulated readings of the manual joints, and the simulated person setting them."""

    def __init__(self, joints: list, attended: bool = True, misses: dict[str, list[float]] | None = None):
        self._lock = threading.Lock()
        self.values = {j.name: float(j.home) for j in joints}
        self.attended = bool(attended)
        self.misses = {k: list(v) for k, v in (misses or {}).items()}
        self.requests: list[Prompt] = []

    def _set(self, prompt: Prompt) -> float:
        with self._lock:
            if prompt.joint not in self.values:
                raise KeyError(f"the simulated rig has no manual joint {prompt.joint!r}")
            miss = self.misses.get(prompt.joint)
            v = float(prompt.value) + (miss.pop(0) if miss else 0.0)
            self.values[prompt.joint] = v
            self.requests.append(prompt)
            return v

    def perform(self, prompt: Prompt) -> Confirmation | None:
        """Attended: the joint set and confirmed by the simulated operator; else None (a person must)."""
        if not self.attended or prompt.kind != "manual_joint":
            return None
        v = self._set(prompt)
        return Confirmation(prompt.key, "rig", "simulator", note=f"the simulated operator set {prompt.joint} to {v:g}")

    def person_confirmed(self, prompt: Prompt) -> None:
        """A person confirmed ``prompt``: the simulated joint is where they set it."""
        self._set(prompt)

    def reading(self) -> dict[str, float]:
        """The emulated readings (the joints' sensor)."""
        with self._lock:
            return dict(self.values)

    def position(self) -> dict[str, float]:
        return self.reading()

    def stop(self) -> None:
        """Nothing runs in the background."""
