"""No restart without a new press, across processes: a refresh of the enable is not a press.

The probe of issue 30, replayed against the plant node and the controller (the PPS, whose
servo rests exactly where it is held): tracking, an e-stop and a reset from a second client
while the first keeps refreshing its enable, never released. Tracking restarted within
0.1 s of the reset and moved the couch 3 mm: the refresh counted as a press. Now the couch
must hold (1 µm on the plant's own joint states) for 2 s after the reset, every refresh must
be refused with the reason, and only a release and a new press lets tracking resume.

And the probe of issue 32: the link from the console cut while the operator holds the
pendant and the couch tracks (no refresh reaches the controller for 1.5 s, the tumour
positions keep coming). The hold lapses and tracking stops; when the link returns, the
pendant's refreshes must not restart it: each is refused for the lapse, the couch holds,
and only a release and a new press lets tracking resume.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from std_srvs.srv import SetBool, Trigger

from couch_interfaces import names
from couch_interfaces.statuses import StatusName

if TYPE_CHECKING:
    from conftest import Probe  # test/conftest.py

#: Largest motion allowed where the couch must hold, m or rad.
HOLD = 1e-6
#: Where the tumour goes once the e-stop is latched, m: tracking would follow it.
AWAY_M = (0.0, 0.003, 0.0)
STARTED = 'idle → tracking: tracking started'


def transitions(probe: Probe) -> list[str]:
    return [s.message for s in probe.statuses if s.name == StatusName.MOTION]


def refreshing(probe: Probe, seconds: float, position_m: object) -> list[SetBool.Response]:
    """For ``seconds``: a tumour position and a refresh of the enable (true, from the first
    client) every 0.1 s. Returns the refreshes' answers."""
    calls = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        probe.tumour(position_m)
        calls.append(probe.enable.call_async(SetBool.Request(data=True)))
        probe.spin(lambda: False, 0.1)
    assert probe.spin(lambda: all(c.done() for c in calls), 10)
    return [c.result() for c in calls]


def call(probe: Probe, client: object) -> Trigger.Response:
    future = client.call_async(Trigger.Request())
    assert probe.spin(future.done, 10)
    return future.result()


def released_and_pressed_tracking_resumes(probe: Probe) -> None:
    """Released and pressed again: tracking resumes and follows the tumour (3 mm), and every
    node still runs."""
    assert probe.press(False).success
    pressed = probe.press(True)
    assert pressed.success, pressed.message
    start, seen = len(probe.joints), len(transitions(probe))
    resumed = refreshing(probe, 2.5, AWAY_M)
    if STARTED not in transitions(probe)[seen:]:
        # An idle suite's run once saw no status of the controller's in those 2.5 s (this
        # process, at the default policy beside the rooms): 3 s more of the same.
        resumed += refreshing(probe, 3.0, AWAY_M)
    assert all(r.success for r in resumed), {r.message for r in resumed}
    assert STARTED in transitions(probe)[seen:], transitions(probe)[seen:]
    moved = probe.moved_since(start)
    assert 0.002 < moved < 0.004, f'tracking moved the couch {moved * 1e3:.3f} mm'
    for name, process in probe.processes.items():
        assert process.returncode is None, f'{name} died:\n{process.output()}'


def test_a_refresh_after_an_estop_and_a_second_clients_reset_does_not_restart_tracking(
        room: Callable[..., Probe]) -> None:
    # A 2 s enable timeout: the refreshes come from this process, which also streams the
    # tumour; held up past 0.5 s on a busy machine, its hold would really have lapsed, and
    # its refreshes would rightly be refused for that.
    # The tumour positions too: a 2 s tracking timeout (0.5 s stale once, the machine busy).
    probe = room('pps', 'enable_timeout_s:=2.0', 'tracking_timeout_s:=2.0')
    second = {s: probe.node.create_client(Trigger, getattr(names, f'SERVICE_{s.upper()}'))
              for s in ('estop', 'reset')}
    assert probe.spin(lambda: all(c.service_is_ready() for c in second.values()), 10)
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 10)
    probe.holding = False  # from here on refreshing() refreshes, and reads every answer
    refreshing(probe, 1.0, (0.0, 0.0, 0.0))  # about a zero displacement: the couch stays
    assert probe.motion_state() == 'tracking', transitions(probe)

    assert call(probe, second['estop']).success
    assert probe.spin(lambda: probe.motion_state() == 'estop', 5), transitions(probe)
    latched = refreshing(probe, 1.2, AWAY_M)  # past the reset hold (1 s); the tumour moves
    assert latched and all(not r.success and r.message.startswith('e-stop latched')
                           for r in latched), {r.message for r in latched}
    reset = call(probe, second['reset'])
    assert reset.success, reset.message
    assert reset.message == 'reset: motion disabled until the enable is released and pressed again'
    start, seen = len(probe.joints), len(transitions(probe))

    after = refreshing(probe, 2.0, AWAY_M)
    moved = probe.moved_since(start)
    assert moved <= HOLD, f'the couch moved {moved * 1e3:.3f} mm after the reset'
    # The plant went on reporting (200 in the 2 s; fewer than 100 read once by this process
    # at the default policy on a loaded machine).
    assert len(probe.joints) - start > 20
    assert after and all(not r.success for r in after), [r.message for r in after]
    reasons = {r.message for r in after}
    assert reasons == {'the enable has been held since before the e-stop: release it and press '
                       'it again'}, reasons
    assert STARTED not in transitions(probe)[seen:]
    assert probe.motion_state() == 'disabled', transitions(probe)[seen:]

    released_and_pressed_tracking_resumes(probe)


def streaming(probe: Probe, seconds: float, position_m: object) -> None:
    """For ``seconds``: a tumour position every 0.1 s, and no refresh of the enable."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        probe.tumour(position_m)
        probe.spin(lambda: False, 0.1)


def test_the_refreshes_after_a_lapse_of_the_enable_do_not_restart_tracking(
        room: Callable[..., Probe]) -> None:
    # A 1 s enable timeout, for the same reason as above: only the cut may lapse the hold.
    # And a 2 s tracking timeout, as above: the tumour positions come from this process too.
    probe = room('pps', 'enable_timeout_s:=1.0', 'tracking_timeout_s:=2.0')
    lapsed = ('the enable lapsed (not refreshed within 1 s: a lost link or a stopped '
              'client); release it and press it again')
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 10)
    probe.holding = False  # refreshing() refreshes, and reads every answer
    refreshing(probe, 1.0, (0.0, 0.0, 0.0))
    assert probe.motion_state() == 'tracking', transitions(probe)

    streaming(probe, 1.5, (0.0, 0.0, 0.0))  # the link is cut: no refresh arrives
    assert probe.motion_state() == 'disabled', transitions(probe)
    assert 'tracking → disabled: enable not refreshed within 1 s' in transitions(probe)
    assert probe.brakes_on(5.0) or probe.still(0.5) < HOLD
    start, seen = len(probe.joints), len(transitions(probe))
    after = refreshing(probe, 2.0, AWAY_M)  # the link is back; the tumour moves 3 mm
    moved = probe.moved_since(start)
    assert moved <= HOLD, f'the couch moved {moved * 1e3:.3f} mm after the link returned'
    assert after and {(r.success, r.message) for r in after} == {(False, lapsed)}, \
        {r.message for r in after}
    assert transitions(probe)[seen:] == []
    status = probe.diagnostic(names.STATUS_MOTION)
    assert status is not None and status.values.get('enable_lapsed') == lapsed, status

    released_and_pressed_tracking_resumes(probe)
