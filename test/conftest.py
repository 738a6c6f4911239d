"""Fixtures of the cross-process tests: the test's side of a simulated room.

``room(model, *params)`` starts the plant node and the controller and returns a
:class:`Probe`: an operator (enable, stop, e-stop, reset), an imaging system (correction
requests, tumour positions) and a recorder (joint states, statuses, tracking errors).
``small_tmpfs`` is a 3 MB file system that fills (the recorder's tests of a full disk).
"""

from __future__ import annotations

import collections
import contextlib
import fcntl
import functools
import os
import subprocess
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PointStamped, TransformStamped, Vector3Stamped
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool, Trigger

from couch_interfaces import names, qos
from couch_interfaces.conversions import (
    StampedTransform,
    StampedVector,
    Status,
    joint_state_from_msg,
    point_to_msg,
    status_from_msg,
    transform_to_msg,
)
from couch_interfaces.processes import NodeProcess

#: The controller's enable timeout in a test's room unless the test gives one, s.
PROBE_ENABLE_TIMEOUT_S = 2.0


class Probe:
    """The test's side of the room: an operator, an imaging system and a recorder.

    ``holding``: the probe refreshes the enable (every 0.15 s, while it spins). A hold let
    go of for longer than the controller's timeout has lapsed, and a lapse is no release:
    the refreshes after it are refused until a false (``press(False)``, or ``repress()``).
    The refused refreshes are counted by reason (``refresh_refusals``) and told in
    ``story()``: a hold that lapsed unintended (the test process held up) shows there.
    While ``holding``, a refresh refused for a lapse is followed by a release and a new
    press, as a person at the pendant would do (``press_again``, default True): this test
    process runs at the default policy, and a busy machine held it up past the 0.5 s
    (a test then waited for a press that never came). A test of the lapse itself holds the
    enable by hand (``holding`` False) or sets ``press_again`` False.
    """

    def __init__(self, node: object, spin_until: Callable[..., bool], model: str) -> None:
        self.node, self._spin = node, spin_until
        self.joint_names = names.joint_names(model)
        self.joints: list[np.ndarray] = []
        self.statuses: list = []
        self.diagnostics: list = []  # every status of every /diagnostics array
        self.errors: list[tuple[int, np.ndarray]] = []
        self.holding = False
        self.press_again = True
        self._let_go = 0  # the probe's own let-goes after a lapse
        self._sent_after: dict[int, int] = {}  # a refresh's id: the let-goes before it
        self._last_press = -1e9
        self._refreshes: list = []  # the refreshes not answered yet
        self.refresh_refusals: collections.Counter[str] = collections.Counter()
        self.processes: dict[str, NodeProcess] = {}
        node.create_subscription(JointState, names.TOPIC_JOINT_STATES, self._on_joints, qos.STATE)
        # The newest motion status and /diagnostics status per name, kept as they arrive:
        # the tests ask for them after every message they spin, and a search of the whole
        # history grew with it (the 1 000-try race bench's probe fell tens of ms behind).
        self._motion: str = 'disabled'
        self._latest: dict[str, object] = {}
        # Called with (arrival time, topic, status) for every status of both topics, in order.
        self.listeners: list[Callable[[float, str, Status], None]] = []
        node.create_subscription(DiagnosticStatus, names.TOPIC_CORRECTION_STATUS,
                                 self._on_status, qos.LATCHED_STATUS)
        node.create_subscription(
            Vector3Stamped, names.TOPIC_TRACKING_ERROR,
            lambda m: self.errors.append((m.header.stamp.sec * 10**9 + m.header.stamp.nanosec,
                                          np.array([m.vector.x, m.vector.y, m.vector.z]))),
            qos.STATE)
        node.create_subscription(DiagnosticArray, names.TOPIC_DIAGNOSTICS, self._on_diagnostics,
                                 qos.STATE)
        self.request_pub = node.create_publisher(TransformStamped, names.TOPIC_CORRECTION_REQUEST,
                                                 qos.COMMAND)
        self.tumour_pub = node.create_publisher(PointStamped, names.TOPIC_TUMOR_POSITION, qos.STATE)
        self.enable = node.create_client(SetBool, names.SERVICE_ENABLE)
        self.services = {s: node.create_client(Trigger, getattr(names, f'SERVICE_{s.upper()}'))
                         for s in ('stop', 'estop', 'reset')}

    def _on_status(self, msg: DiagnosticStatus) -> None:
        status = status_from_msg(msg)
        self.statuses.append(status)
        if status.name == names.STATUS_MOTION:
            self._motion = status.values['to']
        self._tell(names.TOPIC_CORRECTION_STATUS, status)

    def _tell(self, topic: str, status: Status) -> None:
        if self.listeners:
            now_s = time.monotonic()
            for listener in self.listeners:
                listener(now_s, topic, status)

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for raw in msg.status:
            status = status_from_msg(raw)
            self.diagnostics.append(status)
            self._latest[status.name] = status
            self._tell(names.TOPIC_DIAGNOSTICS, status)

    def _on_joints(self, msg: JointState) -> None:
        self.joints.append(joint_state_from_msg(msg, expected_names=self.joint_names,
                                                now_ns=None).position)

    def now_ns(self) -> int:
        return self.node.get_clock().now().nanoseconds

    def spin(self, condition: Callable[[], bool], timeout_s: float) -> bool:
        def check() -> bool:
            if self._refreshes and self._refreshes[0].done():
                self._read_refreshes()
            if self.holding and time.monotonic() - self._last_press > 0.15:
                future = self.enable.call_async(SetBool.Request(data=True))
                self._sent_after[id(future)] = self._let_go
                self._refreshes.append(future)
                self._last_press = time.monotonic()
            return condition()
        return self._spin(self.node, check, timeout_s)

    def _read_refreshes(self) -> None:
        for future in [f for f in self._refreshes if f.done()]:
            self._refreshes.remove(future)
            answer = future.result()
            if answer is not None and not answer.success:
                self.refresh_refusals[answer.message] += 1
                # Only for a true sent since the last let-go: the answers of those sent
                # before it are no news, and a second let-go would undo the new press.
                if (self.holding and self.press_again and 'enable lapsed' in answer.message
                        and self._sent_after.get(id(future)) == self._let_go):
                    # Let go, and press again at the next refresh (a false, then a true).
                    self._let_go += 1
                    self._refreshes.append(self.enable.call_async(SetBool.Request(data=False)))
                    self._last_press = time.monotonic()
            self._sent_after.pop(id(future), None)

    def tumour(self, position_m: object, stamp_ns: int | None = None) -> None:
        """Publish one tumour position (displacement, m), stamped now unless given."""
        stamp_ns = self.now_ns() if stamp_ns is None else stamp_ns
        self.tumour_pub.publish(point_to_msg(StampedVector(np.asarray(position_m, float),
                                                           stamp_ns)))

    def diagnostic(self, name: str) -> object | None:
        """The latest /diagnostics status called ``name``."""
        return self._latest.get(name)

    def repress(self) -> None:
        """Let go of the enable and press it again (one correction per press)."""
        holding, self.holding = self.holding, False
        self.press(False)
        assert self.press(True).success
        self.holding = holding
        assert self.spin(lambda: self.motion_state() == 'idle', 5)

    def wait_ready(self) -> None:
        assert self.spin(lambda: len(self.joints) > 5 and self.enable.service_is_ready()
                         and self.request_pub.get_subscription_count() > 0, 60)

    def call(self, service: str) -> Trigger.Response:
        future = self.services[service].call_async(Trigger.Request())
        assert self.spin(future.done, 10)
        return future.result()

    def press(self, on: bool) -> SetBool.Response:
        future = self.enable.call_async(SetBool.Request(data=on))
        assert self.spin(future.done, 10)
        return future.result()

    def request(self, correction: np.ndarray, stamp_ns: int | None = None,
                frame_id: str = names.FRAME_ROOM) -> int:
        stamp_ns = self.now_ns() if stamp_ns is None else stamp_ns
        msg = transform_to_msg(StampedTransform.from_matrix(correction, stamp_ns))
        msg.header.frame_id = frame_id
        self.request_pub.publish(msg)
        return stamp_ns

    def result(self, stamp_ns: int, results: tuple[str, ...], timeout_s: float = 10.0):  # noqa: ANN201
        def match():  # noqa: ANN202
            for s in self.statuses:
                if (s.values.get('request_stamp_ns') == str(stamp_ns)
                        and s.values.get('result') in results):
                    return s
            return None
        assert self.spin(lambda: match() is not None, timeout_s), self.story() + ''.join(
            f'\n--- {name}:\n{process.output()[-3000:]}' for name, process in
            self.processes.items())
        return match()

    def story(self, last: int = 20) -> str:
        """The last statuses, each run of one repeated message (a flood's rejections, their
        numbers aside) told once with its count: what an assertion message can show of a
        long run."""
        import re
        runs: list[list] = []
        for s in self.statuses:
            shape = re.sub(r'[0-9.]+', '#', s.message)
            if runs and runs[-1][0] == shape:
                runs[-1][2] += 1
            else:
                runs.append([shape, s.message, 1])
        told = '\n'.join(m if n == 1 else f'{m} (and {n - 1} more like it)'
                          for _, m, n in runs[-last:])
        self._read_refreshes()
        refused = ''.join(f'\nrefresh of the enable refused {n}×: {m}'
                          for m, n in self.refresh_refusals.items())
        return told + refused

    def motion_state(self) -> str:
        return self._motion

    def still(self, seconds: float) -> float:
        """How far any joint moved over ``seconds`` of spinning, m or rad."""
        start = len(self.joints)
        self.spin(lambda: False, seconds)
        window = np.array(self.joints[start - 1:])
        return float(np.abs(window - window[0]).max())

    def moved_since(self, start: int) -> float:
        """How far any joint moved from the joint state numbered ``start`` on, m or rad."""
        window = np.array(self.joints[start:])
        return float(np.abs(window - window[0]).max())

    def brakes_on(self, timeout_s: float) -> bool:
        """True once ten joint states in a row are identical: the brakes hold the couch."""
        def frozen() -> bool:
            tail = self.joints[-10:]
            return len(tail) == 10 and all(np.array_equal(tail[0], q) for q in tail)
        return self.spin(frozen, timeout_s)


#: How many of the tests' rooms (``room``) run at once across the xdist workers, beside the
#: one of the ``room`` group's worker. A room is real-time work: its plant at SCHED_FIFO 50
#: (about a fifth of a core) and its controller at 40 (about half a core while it runs).
#: Three at once on two cores took them all (a controller held up 0.13 s lost its 0.1 s
#: arm; a mock device beside them was late at 78 % of its steps): at most two now.
ROOM_SLOTS = 1
_SLOTS = Path(tempfile.gettempdir()) / f'couch-test-room-slots-{os.getuid()}'


@contextlib.contextmanager
def room_slot(timeout_s: float = 240.0) -> Iterator[None]:
    """Hold one of the ROOM_SLOTS (an flock on a file shared by the workers) while a room runs.

    Raises:
        TimeoutError: no slot came free within ``timeout_s``.
    """
    _SLOTS.mkdir(exist_ok=True)
    deadline = time.monotonic() + timeout_s
    while True:
        for k in range(ROOM_SLOTS):
            handle = (_SLOTS / f'slot-{k}').open('a+')
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                handle.close()
                continue
            try:
                yield
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)
                handle.close()
            return
        if time.monotonic() > deadline:
            msg = f'no room slot came free within {timeout_s:g} s'
            raise TimeoutError(msg)
        time.sleep(0.05)


@pytest.fixture
def room_slot_held() -> Iterator[None]:
    """One of the ROOM_SLOTS for the whole test (its teardown after ``suite_process``'s,
    when asked for first, as ``pytest.mark.usefixtures`` does): for tests that start a room
    of their own (the serial bridge's chain)."""
    with room_slot():
        yield


@pytest.fixture
def room(suite_process: Callable[..., NodeProcess], ros_node: object,
         spin_until: Callable[..., bool]) -> Iterator[Callable[..., Probe]]:
    started: list[NodeProcess] = []
    with contextlib.ExitStack() as held:
        yield functools.partial(_start_room, suite_process, ros_node, spin_until, started, held)
        for process in reversed(started):  # stopped before the slot is given back
            process.stop()


def _start_room(suite_process: Callable[..., NodeProcess], ros_node: object,
                spin_until: Callable[..., bool], started: list[NodeProcess],
                held: contextlib.ExitStack, model: str = 'hexapod', *params: str,
                plant_params: tuple[str, ...] = ()) -> Probe:
    """The plant node and the controller of ``model``; ``params`` are the controller's
    (``name:=value``), ``plant_params`` the plant's.

    The controller's enable timeout is ``PROBE_ENABLE_TIMEOUT_S`` unless ``params``
    give one: the probe's hand on the enable is this test process, at the default
    policy, and beside the suite's real-time rooms it was held up past the default
    0.5 s (the hold lapsed, and the test failed for what it did not test). The tests of
    the lapse itself give ``enable_timeout_s:=0.5`` (or another) in ``params``.

    The plant sleeps between its steps (``busy_wait_s:=0``), as in ``couch_room``: the
    suite's workers share the machine's cores, and an active wait would take a third of
    one from them. Its steps are then later (p99 about 0.3 ms instead of 0.05 ms), and
    simulated time is just as exact.
    """
    if not started:  # the test's first room: it waits for a slot, held to its end
        held.enter_context(room_slot())
    # The room's priorities (room.yaml): the plant's loop at SCHED_FIFO 50, the
    # controller at 40. The controller arms the drive at 50 Hz and each arm lasts 0.1 s;
    # at the default policy, beside the suite's other workers, a controller once went
    # without the processor for longer, the plant rightly braked, and the test failed.
    plant_args = ['--ros-args', '-p', f'model:={model}', '-p', 'busy_wait_s:=0.0',
                  '-p', 'thread_priority:=50']
    for p in plant_params:
        plant_args += ['-p', p]
    plant = suite_process('couch_sim', 'couch_plant', *plant_args)
    args = ['--ros-args', '-p', f'model:={model}', '-p', 'thread_priority:=40']
    if not any(p.startswith('enable_timeout_s:=') for p in params):
        args += ['-p', f'enable_timeout_s:={PROBE_ENABLE_TIMEOUT_S}']
    for p in params:
        args += ['-p', p]
    controller = suite_process('couch_controller', 'couch_controller', *args)
    started += [plant, controller]
    probe = Probe(ros_node, spin_until, model)
    probe.processes = {'plant': plant, 'controller': controller}
    probe.wait_ready()
    return probe


@pytest.fixture
def small_tmpfs(tmp_path: Path) -> Iterator[Path]:
    """A 3 MB tmpfs, unmounted after the test; skipped where it cannot be mounted."""
    if os.geteuid() != 0:
        pytest.skip('mounting a tmpfs needs root')
    mount = tmp_path / 'small'
    mount.mkdir()
    done = subprocess.run(['mount', '-t', 'tmpfs', '-o', 'size=3m', 'tmpfs', str(mount)],
                          capture_output=True, text=True, check=False)
    if done.returncode != 0:
        pytest.skip(f'cannot mount a tmpfs: {(done.stderr or done.stdout).strip()[:200]}')
    try:
        yield mount
    finally:
        subprocess.run(['umount', '-l', str(mount)], capture_output=True, check=False)
