"""couch_controller with the simulated couch, across processes.

Corrections land within tolerance (and, on a couch whose drives follow their trajectory
closely, within 10 % of the predicted time); every bad request is rejected with its reason
while the couch holds; enable timeout, stop, e-stop and reset behave as the README says;
tracking a replayed trace reduces e_RMS as the offline evaluator predicts.
"""

from __future__ import annotations

import os
import re
import signal
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PointStamped, TransformStamped, Vector3Stamped
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool, Trigger

from couch_controller.evaluate import evaluate, rms_3d_mm
from couch_interfaces import names, qos
from couch_interfaces.conversions import (
    StampedTransform,
    StampedVector,
    joint_state_from_msg,
    point_to_msg,
    status_from_msg,
    transform_to_msg,
)
from couch_interfaces.processes import NodeProcess
from couch_kinematics.poses import pose_from_correction
from couch_sim.traces import load_trace

KIM = Path(__file__).resolve().parents[1] / 'data' / 'traces' / 'kim'
#: Allowance for the delivery of the goal to the plant on a busy machine, s.
DELIVERY_MARGIN_S = 0.3
SETTLED = re.compile(r'settled: residual ([\d.]+) mm, ([\d.]+)° after ([\d.]+) s \(predicted ([\d.]+) s\)')


@pytest.mark.parametrize(('model', 'time_factor'), [('pps', 1.1), ('tilt_roll', 1.1),
                                                     ('hexapod', None)])
def test_correction_lands_within_tolerance(suite_process: Callable[..., NodeProcess],
                                          model: str, time_factor: float | None) -> None:
    plant = suite_process('couch_sim', 'couch_plant', '--ros-args', '-p', f'model:={model}')
    controller = suite_process('couch_controller', 'couch_controller', '--ros-args',
                               '-p', f'model:={model}')
    client = suite_process('couch_controller', 'couch_send_correction', '--translation-mm',
                           '4', '-12', '6', '--rotation-deg', '1.5', '0.4', '-0.6', '--wait',
                           '--hold-enable', '--timeout-s', '40')
    assert client.wait(timeout_s=120) == 0, client.output() + controller.output() + plant.output()
    found = SETTLED.search(client.output())
    assert found, client.output()
    residual_mm, residual_deg, took_s, predicted_s = (float(g) for g in found.groups())
    assert residual_mm <= 0.1 and residual_deg <= 0.01
    if time_factor is not None:
        # Drives with velocity and acceleration feedforward follow the time-optimal
        # trajectory closely. The Protura-type hexapod does not: its identified position
        # loops lag (the paper's phase lag) and settle a few seconds later.
        # The move time is timed on the couch's joint stamps from the moment the controller
        # sent the goal: the goal's delivery to the plant process is in it, and a loaded
        # machine can hold a message up for a few hundred milliseconds.
        assert took_s <= time_factor * predicted_s + DELIVERY_MARGIN_S, client.output()


class Probe:
    """The test's side of the room: an operator, an imaging system and a recorder."""

    def __init__(self, node: object, spin_until: Callable[..., bool], model: str) -> None:
        self.node, self._spin = node, spin_until
        self.joint_names = names.joint_names(model)
        self.joints: list[np.ndarray] = []
        self.statuses: list = []
        self.errors: list[tuple[int, np.ndarray]] = []
        self.holding = False
        self._last_press = -1e9
        self.processes: dict[str, NodeProcess] = {}
        node.create_subscription(JointState, names.TOPIC_JOINT_STATES, self._on_joints, qos.STATE)
        node.create_subscription(DiagnosticStatus, names.TOPIC_CORRECTION_STATUS,
                                 lambda m: self.statuses.append(status_from_msg(m)),
                                 qos.LATCHED_STATUS)
        node.create_subscription(
            Vector3Stamped, names.TOPIC_TRACKING_ERROR,
            lambda m: self.errors.append((m.header.stamp.sec * 10**9 + m.header.stamp.nanosec,
                                          np.array([m.vector.x, m.vector.y, m.vector.z]))),
            qos.STATE)
        self.request_pub = node.create_publisher(TransformStamped, names.TOPIC_CORRECTION_REQUEST,
                                                 qos.COMMAND)
        self.tumour_pub = node.create_publisher(PointStamped, names.TOPIC_TUMOR_POSITION, qos.STATE)
        self.enable = node.create_client(SetBool, names.SERVICE_ENABLE)
        self.services = {s: node.create_client(Trigger, getattr(names, f'SERVICE_{s.upper()}'))
                         for s in ('stop', 'estop', 'reset')}

    def _on_joints(self, msg: JointState) -> None:
        self.joints.append(joint_state_from_msg(msg, expected_names=self.joint_names,
                                                now_ns=None).position)

    def now_ns(self) -> int:
        return self.node.get_clock().now().nanoseconds

    def spin(self, condition: Callable[[], bool], timeout_s: float) -> bool:
        def check() -> bool:
            if self.holding and time.monotonic() - self._last_press > 0.15:
                self.enable.call_async(SetBool.Request(data=True))
                self._last_press = time.monotonic()
            return condition()
        return self._spin(self.node, check, timeout_s)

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
        assert self.spin(lambda: match() is not None, timeout_s), [s.message for s in self.statuses]
        return match()

    def motion_state(self) -> str:
        motion = [s for s in self.statuses if s.name == 'couch_controller/motion']
        return motion[-1].values['to'] if motion else 'disabled'


@pytest.fixture
def room(suite_process: Callable[..., NodeProcess], ros_node: object,
         spin_until: Callable[..., bool]) -> Callable[..., Probe]:
    def start(model: str = 'hexapod', *params: str) -> Probe:
        plant = suite_process('couch_sim', 'couch_plant', '--ros-args', '-p', f'model:={model}')
        args = ['--ros-args', '-p', f'model:={model}']
        for p in params:
            args += ['-p', p]
        controller = suite_process('couch_controller', 'couch_controller', *args)
        probe = Probe(ros_node, spin_until, model)
        probe.processes = {'plant': plant, 'controller': controller}
        probe.wait_ready()
        return probe
    return start


def still(probe: Probe, seconds: float) -> float:
    """How far any joint moved over ``seconds`` of spinning, m or rad."""
    start = len(probe.joints)
    probe.spin(lambda: False, seconds)
    window = np.array(probe.joints[start - 1:])
    return float(np.abs(window - window[0]).max())


def brakes_on(probe: Probe, timeout_s: float) -> bool:
    """True once ten joint states in a row are identical: the brakes hold the couch."""
    def frozen() -> bool:
        tail = probe.joints[-10:]
        return len(tail) == 10 and all(np.array_equal(tail[0], q) for q in tail)
    return probe.spin(frozen, timeout_s)


def test_bad_requests_are_rejected_and_the_couch_holds(room: Callable[..., Probe],
                                                      tmp_path: Path) -> None:
    zones = tmp_path / 'zones.yaml'
    zones.write_text('- {name: nozzle, low_m: [-0.1, 0.63, -0.3], high_m: [0.1, 0.8, 0.0], '
                     'buffer_m: 0.02}\n')
    probe = room('hexapod', f'keep_out_zones_file:={zones}')
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 10)
    ok = pose_from_correction([0.0, 0.0, 0.002], [0, 0, 0])
    nan_request = transform_to_msg(StampedTransform.from_matrix(ok, probe.now_ns()))
    nan_request.transform.translation.x = float('nan')
    skewed = transform_to_msg(StampedTransform.from_matrix(ok, probe.now_ns()))
    skewed.transform.rotation.w = 0.9  # not a unit quaternion: not a rigid motion
    cases = [
        (nan_request, 'not finite|NaN|non-finite'),
        (skewed, 'quaternion'),
    ]
    for msg, match in cases:
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        probe.request_pub.publish(msg)
        status = probe.result(stamp, ('rejected',))
        assert re.search(match, status.message, re.IGNORECASE), status.message
    stamp = probe.request(ok, frame_id='table_top')
    assert 'frame' in probe.result(stamp, ('rejected',)).message
    stamp = probe.request(ok, stamp_ns=probe.now_ns() - 2 * 10**9)
    assert 'old' in probe.result(stamp, ('rejected',)).message
    stamp = probe.request(pose_from_correction([0.0, 0.0, 0.2], [0, 0, 0]))
    assert 'exceeds the configured maximum' in probe.result(stamp, ('rejected',)).message
    stamp = probe.request(pose_from_correction([0.0, 0.04, 0.0], [0, 0, 0]))
    assert "keep-out zone 'nozzle'" in probe.result(stamp, ('rejected',)).message
    assert still(probe, 1.0) < 1e-6
    # And a good one after all that moves the couch.
    stamp = probe.request(ok)
    assert probe.result(stamp, ('settled',), 30).values['result'] == 'settled'


def test_enable_timeout_stop_estop_and_reset(room: Callable[..., Probe]) -> None:
    probe = room('pps')
    big = pose_from_correction([0.0, 0.08, 0.0], [0, 0, 0])  # 80 mm: about 1.8 s of motion
    # Not enabled: refused.
    stamp = probe.request(big)
    assert 'motion not allowed' in probe.result(stamp, ('rejected',)).message
    # Enabled, then released by not refreshing it: soft stop, aborted, the couch holds.
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 10)
    stamp = probe.request(big)
    probe.result(stamp, ('accepted',))
    probe.holding = False
    aborted = probe.result(stamp, ('aborted',), 5)
    assert 'enable not refreshed' in aborted.message
    probe.spin(lambda: False, 1.5)  # decelerating at the limit
    moved = still(probe, 1.0)
    assert moved < 1e-5
    y = probe.joints[-1][1]
    assert 0.0 < y < 0.08 - 1e-3  # stopped part way
    # Stop while held: stopped, enable must be released and pressed again.
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 5)
    stamp = probe.request(pose_from_correction([0.0, -0.08, 0.0], [0, 0, 0]))
    probe.result(stamp, ('accepted',))
    probe.spin(lambda: False, 0.5)
    assert probe.call('stop').success
    assert 'stop requested' in probe.result(stamp, ('aborted',)).message
    probe.spin(lambda: False, 1.5)
    assert still(probe, 0.5) < 1e-5 and probe.motion_state() == 'stopped'
    stamp = probe.request(big)
    assert 'motion not allowed' in probe.result(stamp, ('rejected',)).message
    probe.holding = False
    probe.press(False)
    assert probe.press(True).success
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 5)
    # E-stop: latched; enable refused until reset.
    assert probe.call('estop').success
    assert probe.spin(lambda: probe.motion_state() == 'estop', 5)
    stamp = probe.request(big)
    assert 'estop' in probe.result(stamp, ('rejected',)).message
    assert not probe.press(True).success
    # The brakes hold every joint exactly once the plant has the e-stop (states already in
    # flight from before it may still show the servo's last nanometres).
    assert brakes_on(probe, 5.0)
    assert still(probe, 0.5) == 0.0
    assert probe.call('reset').success
    assert probe.spin(lambda: probe.motion_state() == 'idle', 5)  # held enable re-arms it
    stamp = probe.request(pose_from_correction([0.0, 0.0, 0.003], [0, 0, 0]))
    assert probe.result(stamp, ('settled',), 30).values['result'] == 'settled'


def freeze(process: NodeProcess, probe: Probe, seconds: float) -> None:
    """Hold ``process`` up (SIGSTOP) for ``seconds`` while the probe goes on, then resume it."""
    os.killpg(process.pid, signal.SIGSTOP)
    try:
        probe.spin(lambda: False, seconds)
    finally:
        os.killpg(process.pid, signal.SIGCONT)


def test_a_held_up_controller_holds_its_state_and_a_silent_couch_faults(
        room: Callable[..., Probe]) -> None:
    """A controller that the machine held up for longer than its watchdogs' timeouts does
    not blame the couch for the states and enables waiting in its queue; a couch that falls
    silent for as long is a fault."""
    probe = room('pps')
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 10)
    freeze(probe.processes['controller'], probe, 0.8)  # > enable and state timeouts (0.5 s)
    probe.spin(lambda: False, 1.0)
    motion = [s.message for s in probe.statuses if s.name == 'couch_controller/motion']
    assert probe.motion_state() == 'idle', motion
    freeze(probe.processes['plant'], probe, 0.8)
    assert probe.spin(lambda: probe.motion_state() == 'fault', 5)
    motion = [s.message for s in probe.statuses if s.name == 'couch_controller/motion']
    assert 'couch state not arriving' in motion[-1], motion


@pytest.mark.long
def test_tracking_a_replayed_trace_matches_the_offline_evaluator(room: Callable[..., Probe]) -> None:
    trace = load_trace(KIM / 'LiverTraj_LargeSI70s_robot.txt', 'kim').head(30.0)
    probe = room('hexapod', 'predictor:=pattern')
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 10)
    # Replay the trace in real time as the imaging system would, stamped when true.
    start_ns = probe.now_ns()
    sent: dict[int, np.ndarray] = {}
    k = 0

    def publish_due() -> bool:
        nonlocal k
        now = probe.now_ns()
        while k < trace.t_s.size and start_ns + int(trace.t_s[k] * 1e9) <= now:
            stamp = start_ns + int(trace.t_s[k] * 1e9)
            probe.tumour_pub.publish(point_to_msg(StampedVector(trace.position_m[k], stamp)))
            sent[stamp] = trace.position_m[k]
            k += 1
        return k >= trace.t_s.size

    assert probe.spin(publish_due, trace.duration_s + 10)
    assert probe.motion_state() == 'tracking', [
        (s.message, s.values.get('to')) for s in probe.statuses
        if s.name == 'couch_controller/motion']
    probe.spin(lambda: False, 0.3)  # the last tracking errors
    errors = {stamp: e for stamp, e in probe.errors if stamp in sent}
    assert len(errors) > 0.95 * len(sent)
    stamps = sorted(errors)
    live_static = rms_3d_mm(np.array([sent[s] for s in stamps]))
    live_tracking = rms_3d_mm(np.array([errors[s] for s in stamps]))
    live = 1.0 - live_tracking / live_static
    offline = evaluate(trace, predictor='pattern').reduction
    assert live == pytest.approx(offline, rel=0.2), (live, offline)
    # The stream stops: tracking holds and ends.
    assert probe.spin(lambda: probe.motion_state() == 'idle', 5)
    assert any('tracking input stale' in s.message for s in probe.statuses)
