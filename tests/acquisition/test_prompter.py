"""The operator prompter's terminal: an Enter typed before a prompt was shown does not confirm
it; the end of the terminal's input (a dropped session) is not an answer and is not read again
and again: a scan's prompt goes on as in a run without a terminal (``prompt.json`` stays for
``btfrig confirm``, then exit 7 after ``wait_s``)."""

from __future__ import annotations

import io
import os
import threading
import time

import pytest

from btfrig.acquisition.control import OperatorPrompter, waiting_prompt
from btfrig.core.errors import OperatorNeeded
from btfrig.rig.operator import Prompt

PROMPT = Prompt(key="joint/arc=30", action="turn the light arc to the 30 deg mark", kind="manual_joint", slot="joint/arc")


class Screen(io.StringIO):
    """What the prompter shows; ``on_prompt()`` runs once the prompt is on it."""

    def __init__(self, on_prompt=None):
        super().__init__()
        self.on_prompt = on_prompt

    def write(self, text):
        n = super().write(text)
        if "press Enter here" in text and self.on_prompt is not None:
            self.on_prompt()
        return n


@pytest.mark.parametrize("folder", [True, False], ids=["scan folder", "no folder"])
def test_an_enter_typed_before_the_prompt_does_not_confirm_it(tmp_path, folder):
    r, w = os.pipe()
    os.write(w, b"\n")                                  # pressed before anything was asked
    shown = threading.Event()
    events = []
    with os.fdopen(r) as stdin:
        p = OperatorPrompter(tmp_path if folder else None, resume="again", interactive=True, stdin=stdin,
                             stream=Screen(shown.set), poll_s=0.02)
        done = []
        t = threading.Thread(target=lambda: done.append(p(PROMPT, lambda ev, **kw: events.append(ev))), daemon=True)
        t.start()
        assert shown.wait(10)
        time.sleep(0.3)
        assert t.is_alive() and not done                # still waiting: the early Enter was discarded
        os.write(w, b"\n")
        t.join(10)
    os.close(w)
    assert done and done[0].how == "terminal" and done[0].key == PROMPT.key
    assert not (tmp_path / "prompt.json").exists()


def test_a_scans_terminal_that_closes_goes_on_as_a_run_without_one(tmp_path):
    r, w = os.pipe()
    events = []
    t = [0.0]

    def sleep(s):
        t[0] += s

    with os.fdopen(r) as stdin:
        p = OperatorPrompter(tmp_path, resume="btfrig scan --resume X", interactive=True, stdin=stdin,
                             stream=Screen(lambda: os.close(w)), poll_s=0.02, wait_s=5.0,
                             clock=lambda: t[0], sleep=sleep)
        with pytest.raises(OperatorNeeded, match=r"no terminal \(waited 5 s\)"):
            p(PROMPT, lambda ev, **kw: events.append(ev))
    assert events == ["prompt", "prompt_terminal_closed", "prompt_unanswered"]
    assert 5.0 <= t[0] < 5.1                             # waited its wait_s on its clock, not a busy loop
    assert waiting_prompt(tmp_path)["prompt"]["key"] == PROMPT.key    # left for `btfrig confirm`
