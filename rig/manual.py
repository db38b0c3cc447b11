"""Joints the operator sets by hand (``driver = "manual"`` in the chain): a camera moved along a
tripod's marks, a hand-held flash, a detented turntable.

A move of such a joint is a request to a person, and btfrig has one way to ask a person: an
operator prompt (:class:`~btfrig.rig.operator.Prompt`, kind ``"manual_joint"``) asked by the
capture engine (:mod:`btfrig.acquisition.engine`), which shows it on the terminal, writes it to
the folder's ``prompt.json``, sends it as a notification and waits for Enter or ``btfrig confirm
DIR`` (:class:`btfrig.acquisition.control.OperatorPrompter`). This module asks nobody itself:

* :class:`ManualJoints` keeps the settings confirmed in this run. A move whose target differs
  from the confirmed setting by more than the joint's tolerance raises
  :class:`~btfrig.rig.errors.ManualSettingNeeded` carrying the prompt (:func:`joint_prompt`),
  before anything moves; the engine asks it and tries the step again. A move outside the engine
  (no one to ask) stops there with the same error, exit 7, never guessing.
* :meth:`ManualJoints.confirm` records a confirmation. Where the joint has a reading (a sensor on
  the joint; on the simulated rig the emulated joint), it is read and compared with the target:
  off by more than the tolerance, the setting is refused with what was read, and the engine asks
  again. Where it has none, the person's confirmation is what is recorded (the scan log's
  ``confirmed`` event: how, by whom, when).

One prompt per change of a joint's target: the key is ``joint/<name>=<value>``, so a resumed run
whose first missing step needs the same setting asks the same prompt (and takes a ``btfrig
confirm`` given for it after the run stopped), and consecutive steps at one setting ask nothing.
The planner orders the steps so that a manual joint changes rarely: the motion model charges each
change its ``manual_s`` before the motors' move (:class:`btfrig.rig.motion.RigMotion`), and the
plan visits each setting once when that is faster than the tour (docs/planner.md).
"""

from __future__ import annotations

from typing import Callable, Protocol

from btfrig.rig.errors import LimitError, ManualSettingNeeded
from btfrig.rig.operator import Confirmation, Prompt


def units_of(joint) -> str:
    return "deg" if joint.units == "deg" else "mm"


def joint_prompt(rig: str, joint, value: float, current: float | None = None, problem: str = "") -> Prompt:
    """The prompt to set ``joint`` (a :class:`rig.chain.Joint`) to ``value``: the joint's ``prompt``
    with ``{name}``, ``{value:g}`` and ``{units}`` filled in, or "Set joint NAME to VALUE UNITS";
    ``current`` (the last reading or setting known) and ``problem`` (why it is asked again) go
    into the detail."""
    units = units_of(joint)
    if joint.prompt:
        try:
            action = joint.prompt.format(name=joint.name, value=value, units=units)
        except (KeyError, IndexError, ValueError, AttributeError):
            action = f"{joint.prompt} ({joint.name} = {value:g} {units})"
    else:
        action = f"Set joint {joint.name} to {value:g} {units}"
    detail = [f"rig {rig!r}, manual joint {joint.name}: {value:g} {units} (within {joint.tolerance:g} {units})"]
    if current is not None:
        detail.append(f"now {current:g} {units}")
    if problem:
        detail.append(problem)
    return Prompt(f"joint/{joint.name}={value:g}", action, "manual_joint", f"joint:{joint.name}", "; ".join(detail),
                  joint=joint.name, value=float(value))


class Hands(Protocol):
    """What a rig may have at its manual joints besides a person (all optional): ``reading()``,
    the joints' measured readings by name (a sensor; the simulated rig's emulated joints);
    ``perform(prompt)``, a :class:`Confirmation` when something sets the joint itself (the
    simulated operator of an attended simulated rig), else None; ``person_confirmed(prompt)``,
    told when a person confirmed a setting (the simulated rig's stand-in for the person's hand)."""


class ManualJoints:
    """The manual joints of a rig: the settings confirmed in this run, and the prompts to change them.

    ``hands``: see :class:`Hands` (None: a person and nothing else, no reading)."""

    def __init__(self, rig: str, joints: list, hands=None):
        self.rig = rig
        self.joints = {j.name: j for j in joints}
        self.hands = hands
        self.confirmed: dict[str, float] = {}

    def __bool__(self) -> bool:
        return bool(self.joints)

    def check_limits(self, targets: dict[str, float]) -> None:
        for name, v in targets.items():
            j = self.joints[name]
            if not j.min - 1e-9 <= v <= j.max + 1e-9:
                raise LimitError("operator", "-", f"manual joint {name} target {v:g} outside [{j.min:g}, {j.max:g}]")

    def readings(self) -> dict[str, float] | None:
        """The measured readings (None: the joints have no reading)."""
        fn: Callable | None = getattr(self.hands, "reading", None)
        return None if fn is None else {k: float(v) for k, v in fn().items() if k in self.joints}

    def positions(self) -> dict[str, float]:
        """Where the kinematics take the joints to be: the reading where there is one, else the
        confirmed setting (a joint not yet set: its home)."""
        out = {n: self.confirmed.get(n, j.home) for n, j in self.joints.items()}
        out.update(self.readings() or {})
        return out

    def pending(self, targets: dict[str, float]) -> list[Prompt]:
        """The prompts ``targets`` need: one per joint whose target differs from its confirmed
        setting (or, with a reading, from what is read) by more than its tolerance."""
        self.check_limits(targets)
        read = self.readings() or {}
        out = []
        for name, v in targets.items():
            j = self.joints[name]
            cur = self.confirmed.get(name)
            if cur is not None and abs(cur - v) <= j.tolerance:
                continue
            if name in read and abs(read[name] - v) <= j.tolerance:
                self.confirmed[name] = read[name]        # a sensor shows it set: nothing to ask
                continue
            out.append(joint_prompt(self.rig, j, v, read.get(name, cur)))
        return out

    def move(self, targets: dict[str, float]) -> dict[str, float]:
        """The readings once every target is set; :class:`ManualSettingNeeded` with the prompts
        when a target is not confirmed (nothing asked here: the capture engine asks)."""
        need = self.pending(targets)
        if need:
            raise ManualSettingNeeded(need)
        return self.positions()

    def perform(self, prompt: Prompt) -> Confirmation | None:
        fn = getattr(self.hands, "perform", None)
        return None if fn is None else fn(prompt)

    def confirm(self, prompt: Prompt, conf: Confirmation) -> str | None:
        """Record ``conf`` for ``prompt``; with a reading, check it first: a message saying what
        was read when it is off the target by more than the tolerance (the setting is not
        recorded; ask again), else None."""
        j = self.joints[prompt.joint]
        if conf.how != "rig":
            told = getattr(self.hands, "person_confirmed", None)
            if told is not None:
                told(prompt)
        read = (self.readings() or {}).get(j.name)
        units = units_of(j)
        if read is not None and abs(read - prompt.value) > j.tolerance:
            return (f"{j.name} reads {read:g} {units}, {read - prompt.value:+g} {units} from {prompt.value:g} "
                    f"(tolerance {j.tolerance:g} {units})")
        self.confirmed[j.name] = float(prompt.value if read is None else read)
        return None

    def forget(self) -> None:
        """Nothing assumed of what the operator did (a new connection); the next move asks again."""
        self.confirmed = {}
