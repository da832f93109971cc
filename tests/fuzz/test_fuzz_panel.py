"""Fuzzing the operator panel's inputs (``panel/server.py`` ``check_settings`` and the robot
side's command handling, ``panel/protocol.py`` ``RunSettings`` / ``Command``).

viser bounds its widgets in the browser only, so a client can send anything. Properties:
``check_settings`` refuses with one ``ValueError`` line naming the setting, or the settings
are ones the controls offer; a random ``Command`` never escapes ``Panel._handle`` (an operator
mistake must not take the panel down), and a run starts only with settings that pass
``check_settings``. The page process is not started: ``_handle`` is what its commands reach.
"""

from __future__ import annotations

import pytest
from fuzz.common import scalars
from hypothesis import given
from hypothesis import strategies as st

from reconvla_ur5.control.config import MAX_K
from reconvla_ur5.control.operator import OperatorChannel
from reconvla_ur5.panel import protocol as p
from reconvla_ur5.panel.server import Panel, check_settings

CHOICES = p.Choices(tasks=("wipes_near_red_cup", "red_container_near_blue_bin"), conditions=("standard", "lighting"))
FIELDS = ("task", "condition", "mode", "k", "episodes", "seed")
anything = st.one_of(scalars, st.sampled_from((None, [], {}, (1,), b"x", object())), st.lists(scalars, max_size=3))


@st.composite
def settings_values(draw):
    base = {"task": CHOICES.tasks[0], "condition": "standard", "mode": "cqr", "k": 10, "episodes": 1, "seed": 0}
    for name in draw(st.lists(st.sampled_from(FIELDS), max_size=3, unique=True)):
        base[name] = draw(st.one_of(anything, st.sampled_from((CHOICES.tasks[1], "lighting", "default", 1, MAX_K,
                                                               MAX_K + 1, 0, p.MAX_EPISODES, p.MAX_SEED,
                                                               p.MAX_SEED + 1, -1, 1.0, True))))
    return p.RunSettings(**base)


def _valid(s: p.RunSettings) -> bool:
    def integer(v, lo, hi):
        return isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi
    return (s.task in CHOICES.tasks and s.condition in CHOICES.conditions and s.mode in CHOICES.modes
            and integer(s.k, 1, MAX_K) and integer(s.episodes, 1, p.MAX_EPISODES) and integer(s.seed, 0, p.MAX_SEED))


@given(s=settings_values())
def test_check_settings(s):
    try:
        check_settings(s, CHOICES)
    except ValueError as err:
        text = str(err)
        assert "\n" not in text and text.split(":")[0] in ("task", "condition", "mode", "K", "episodes", "seed")
        assert not _valid(s)
    else:
        assert _valid(s)


@pytest.fixture
def panel():
    started = []
    channel = OperatorChannel()
    panel = Panel(channel, settings=p.RunSettings(task=CHOICES.tasks[0]), choices=CHOICES,
                  start_run=lambda s: started.append(s), label_trials=True)
    panel.started = started
    yield panel
    channel.close()


@st.composite
def commands(draw):
    action = draw(st.one_of(st.sampled_from(p.ACTIONS), st.sampled_from(("", "START", "_x", "quit")), st.text(max_size=6)))
    payload = draw(st.one_of(
        st.dictionaries(st.sampled_from(("settings", "confirmed", "trial", "success", "note", "count", "x")),
                        anything, max_size=4),
        st.builds(lambda s: {"settings": s}, settings_values())))
    return p.Command(client_id=draw(st.integers(-1, 5)), action=action, payload=payload)


@given(cmds=st.lists(commands(), min_size=1, max_size=6))
def test_random_commands_never_escape(panel, cmds):
    for cmd in cmds:
        panel._handle(cmd)  # must not raise
        panel.wait_for_run(5.0)
    for s in panel.started:
        check_settings(s, CHOICES)  # only offered settings ever started a run
    panel.started.clear()
