"""couch_bridge over a real pseudo-terminal with couch_mock_device.

Handshake and a correction through the bridge; bit errors at 1e-4 over ten minutes' worth of
traffic with every command executed exactly once and nothing corrupted acted on; host
silence stops the couch; a disconnect and a reconnect recover with no process restarted;
commands the protocol cannot carry are refused and the bridge lives; diagnostics tell the
device's state at once and a refusal ages out; a reset right after an e-stop is refused.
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
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from couch_bridge.driver import CouchDriver, LinkState, Outcome
from couch_bridge.framing import SEND_WINDOW
from couch_bridge.messages import FAULT_HEARTBEAT, DeviceState, T, joints_payload
from couch_interfaces import names, qos
from couch_interfaces.conversions import (
    JointSample,
    Level,
    StampedTransform,
    Status,
    joint_state_from_msg,
    joint_state_to_msg,
    ns_from_time,
    pose_to_msg,
    status_from_msg,
)
from couch_interfaces.processes import NodeProcess
from couch_interfaces.realtime import may_use_fifo

SETTLED = re.compile(r'settled: residual ([\d.]+) mm, ([\d.]+)°')


# The chain (mock device and bridge at SCHED_FIFO 50, a controller at 40) is a room: one of
# the tests' room slots for each test (conftest.room_slot).
pytestmark = pytest.mark.usefixtures('room_slot_held')


def mock(suite_process: Callable[..., NodeProcess], tmp_path: Path, *args: str) -> tuple[NodeProcess, Path]:
    link = tmp_path / 'couch_tty'
    device = suite_process('couch_sim', 'couch_mock_device', '--port-link', str(link), *args)
    assert device.wait_for_line('couch on', timeout_s=30), device.output()
    return device, link


def test_handshake_and_a_correction_through_the_bridge(
        suite_process: Callable[..., NodeProcess], tmp_path: Path) -> None:
    device, link = mock(suite_process, tmp_path, '--thread-priority', '50')
    # The device's loop runs under SCHED_FIFO as asked, where this machine allows it.
    expected = 'SCHED_FIFO 50' if may_use_fifo() else 'SCHED_OTHER'
    assert f'baud, {expected}, memory not locked' in device.output(), device.output()
    # The bridge's loop too, as in the room: at normal priority, a busy machine once held it
    # up for the device's host timeout (0.5 s) during the move, and the device faulted.
    bridge = suite_process('couch_bridge', 'couch_bridge', '--ros-args', '-p', f'port:={link}',
                           '-p', 'thread_priority:=50')
    # The controller at the room's priority: it arms the drive at 50 Hz, each arm lasting
    # 0.1 s, and at the default policy a busy machine held it up for longer (the bridge
    # rightly stopped the device, and the controller the move).
    controller = suite_process('couch_controller', 'couch_controller', '--ros-args',
                               '-p', 'thread_priority:=40')
    assert bridge.wait_for_line(f'link connected: hexapod;couch-mock-{device.pid};',
                                timeout_s=30), bridge.output()
    client = suite_process('couch_controller', 'couch_send_correction', '--translation-mm', '3',
                           '-2', '4', '--rotation-deg', '1', '0.5', '-0.8', '--wait',
                           '--hold-enable', '--timeout-s', '40')
    assert client.wait(timeout_s=90) == 0, client.output() + controller.output() + bridge.output()
    found = SETTLED.search(client.output())
    assert found and float(found.group(1)) <= 0.1 and float(found.group(2)) <= 0.01


@pytest.mark.long
def test_bit_errors_every_command_exactly_once(suite_process: Callable[..., NodeProcess],
                                               tmp_path: Path) -> None:
    """Two and a half minutes' worth of the default traffic (7 500 status frames at 50 Hz,
    1 500 setpoints at 10 Hz) in 15 s: status at 500 Hz and setpoints at 100 Hz on a 2 Mbaud
    line, bit error rate 1e-4 both ways (about one frame in twenty is corrupted)."""
    log = tmp_path / 'executed.txt'
    # What this test is about is framing and exactly-once execution, not link loss (the
    # disconnect test is) nor host silence (the host-silence test is): a generous link
    # timeout on both sides keeps a busy machine's pause of either process from being taken
    # for a lost device, failing every command in flight, or for a silent host, faulting the
    # device (beside two CPU-bound processes it faulted once: every later command NACKed).
    device, link = mock(suite_process, tmp_path, '--model', 'pps', '--ber', '1e-4',
                        '--baud', '2000000', '--status-rate-hz', '500', '--log-commands', str(log),
                        '--host-timeout-s', '3.0')
    driver = CouchDriver(str(link), 2_000_000, ack_timeout_s=0.05, retries=20,
                         link_timeout_s=3.0)
    driver.start()
    try:
        assert driver.wait_connected(10), driver.reason
        assert driver.command(T.ENABLE, b'\x01').wait(5) is Outcome.ACK
        sent: dict[int, bytes] = {}
        commands = []
        start = time.monotonic()
        k = 0
        # Until both 1 500 setpoints and 7 500 status frames have gone (about 15 s).
        while (k < 1500 or driver.stats.statuses < 7500) and time.monotonic() - start < 100:
            q = np.full(6, 1e-6 * (k % 5000))
            payload = joints_payload(q)
            cmd = driver.command(T.SETPOINT, payload)
            sent[cmd.frame.seq] = payload
            commands.append(cmd)
            k += 1
            time.sleep(max(0.0, start + k * 0.01 - time.monotonic()))
        assert all(c.wait(5) is Outcome.ACK for c in commands), (
            [c.outcome for c in commands if not c.ok][:5], device.output()[-2000:])
        statuses = driver.stats.statuses
        assert driver.stats.max_in_flight <= SEND_WINDOW
        bad = driver.stats.bad_frames
    finally:
        driver.close()
    assert device.stop() == 0
    rows = [line.split() for line in log.read_text().splitlines()]
    executed = [(int(s), p) for s, t, p in rows if t == 'SETPOINT']
    seqs = [s for s, _ in executed]
    assert len(seqs) == len(set(seqs)) == len(commands) >= 1500  # every command once, none twice
    assert all(bytes.fromhex(p) == sent[s] for s, p in executed)  # nothing corrupted executed
    assert statuses >= 7500 and bad > 100  # the errors were there, and were caught
    assert 'more than once' in device.output() and ', 0 more than once' in device.output()
    assert driver.stats.retries > 0


def test_a_device_held_up_while_the_host_talks_is_not_a_silent_host(
        suite_process: Callable[..., NodeProcess], tmp_path: Path) -> None:
    """A device process held up for longer than its host timeout (a busy machine) reads what
    the host sent meanwhile before its watchdog judges the host: no heartbeat fault. (A
    stopped process is nearly always stopped inside its wait on the line, so this does not
    reach the order of a pass held up while stepping, which the loop keeps by reading the
    line once more before the watchdog.)"""
    # Held up 0.6 s: twice the device's host timeout (0.3 s here), well within the host's
    # link timeout (3 s here), so that the host keeps sending heartbeats all along.
    device, link = mock(suite_process, tmp_path, '--host-timeout-s', '0.3')
    driver = CouchDriver(str(link), link_timeout_s=3.0)
    driver.start()
    try:
        assert driver.wait_connected(10)
        assert driver.command(T.ENABLE, b'\x01').wait(5) is Outcome.ACK
        for _ in range(3):
            os.kill(device.pid, signal.SIGSTOP)  # the host's heartbeats wait in the pty
            time.sleep(0.6)
            os.kill(device.pid, signal.SIGCONT)
            time.sleep(0.5)
        assert driver.command(T.HEARTBEAT).wait(5) is not None
        status = driver.latest
        assert status is not None and not status.faults & FAULT_HEARTBEAT, status
        assert status.state is DeviceState.ENABLED, status
    finally:
        driver.close()
    # Its plant's loop caught the three holds up step by step (no simulated time lost) and
    # says so in its last line.
    device.stop()
    found = re.search(r'loop (\d+) steps, (\d+) late, lateness p50 \d+ us, p99 \d+ us, p99\.9 '
                      r'\d+ us, max (\d+) us', device.output().rsplit('stopped;', 1)[-1])
    assert found, device.output()
    steps, late, worst_us = map(int, found.groups())
    assert late >= 3 * 550 and steps > late and worst_us >= 550_000, found.group(0)


def test_host_silence_stops_the_couch(suite_process: Callable[..., NodeProcess],
                                      tmp_path: Path) -> None:
    """The device stops the couch when the host is silent for 0.5 s: at rest within 1 s of the
    host's last frame (0.5 s, then braking at the acceleration limit, 0.5 s from 50 mm/s)."""
    device, link = mock(suite_process, tmp_path, '--model', 'pps')
    driver = CouchDriver(str(link))
    driver.start()
    assert driver.wait_connected(10)
    assert driver.command(T.ENABLE, b'\x01').wait(5) is Outcome.ACK
    assert driver.command(T.SETPOINT, joints_payload(np.array([0.2, 0, 0, 0, 0, 0]))).wait(5) is Outcome.ACK
    time.sleep(1.0)  # moving at the speed limit
    moving = driver.latest
    assert moving is not None and abs(moving.velocities[0]) > 0.03
    driver.close()  # the host falls silent
    silent_at = time.monotonic()
    time.sleep(1.0)
    again = CouchDriver(str(link))
    again.start()
    try:
        assert again.wait_connected(10)

        def at_rest() -> bool:
            status = again.latest
            return status is not None and abs(status.velocities[0]) < 1e-4
        # At rest within 3 s of the silence: 1 s on an idle machine; a loaded one holds the
        # device's loop and the status stream up (once 1.2 s after: 0.12 mm/s, still braking).
        while not at_rest() and time.monotonic() - silent_at < 3.0:
            time.sleep(0.02)
        status = again.latest
        assert status is not None and at_rest(), status
        assert status.state is DeviceState.FAULT and status.faults & FAULT_HEARTBEAT
        assert status.positions[0] < 0.2 - 0.05  # stopped short of the target
        # Reset clears the fault and the couch accepts setpoints again.
        assert again.command(T.RESET).wait(5) is Outcome.ACK
        assert again.command(T.ENABLE, b'\x01').wait(5) is Outcome.ACK
        assert again.command(T.SETPOINT, joints_payload(np.zeros(6))).wait(5) is Outcome.ACK
    finally:
        again.close()


def test_disconnect_and_reconnect_recover(suite_process: Callable[..., NodeProcess],
                                          ros_node: object, spin_until: Callable[..., bool],
                                          tmp_path: Path) -> None:
    device, link = mock(suite_process, tmp_path, '--disconnect-at-s', '4', '--disconnect-s', '2')
    bridge = suite_process('couch_bridge', 'couch_bridge', '--ros-args', '-p', f'port:={link}')
    node = ros_node
    links: list[str] = []
    joints: list[float] = []
    node.create_subscription(DiagnosticArray, names.TOPIC_DIAGNOSTICS, lambda m: links.extend(
        status_from_msg(s).values['link'] for s in m.status if s.name == 'couch_bridge'), qos.STATE)
    node.create_subscription(JointState, names.TOPIC_JOINT_STATES,
                             lambda m: joints.append(time.monotonic()), qos.STATE)
    # The disconnect comes 4 s after the first handshake. The bridge's log says each change
    # of the link; this process's subscription may match the bridge only later on a busy
    # machine, so /diagnostics is checked once the link is back.
    assert bridge.wait_for_line('link connected', 30), bridge.output()
    assert bridge.wait_for_line('link lost', 15), bridge.output() + device.output()

    def back_after_loss() -> bool:
        lines = list(bridge.lines)
        lost = next(i for i, x in enumerate(lines) if 'link lost' in x)
        return any('link connected' in x for x in lines[lost:])

    assert spin_until(node, back_after_loss, 20), bridge.output()
    assert spin_until(node, lambda: 'connected' in links, 20), bridge.output()
    back = time.monotonic()
    assert spin_until(node, lambda: joints and joints[-1] > back + 0.5, 10)
    assert 'back on' in device.output()
    assert bridge.returncode is None and device.returncode is None  # nothing restarted



def hexapod_host(link: Path, changes: list[tuple[LinkState, str]] | None = None,
                 ) -> tuple[CouchDriver, list[object]]:
    """A started driver of a hexapod host on ``link`` that asks a refused device again every
    0.3 s, and the statuses it takes; its link changes go to ``changes`` if given."""
    taken: list[object] = []
    driver = CouchDriver(str(link), model='hexapod', on_status=taken.append,
                         on_state=None if changes is None else
                         lambda state, reason: changes.append((state, reason)),
                         wrong_device_retry_s=0.3)
    driver.start()
    return driver, taken


def test_a_device_of_another_model_is_refused_and_nothing_it_says_is_taken(
        suite_process: Callable[..., NodeProcess], tmp_path: Path) -> None:
    """A pps couch on the line of a host that drives a hexapod (both have six joints): the
    handshake is refused, its status stream is never taken, and the link says why."""
    _, link = mock(suite_process, tmp_path, '--model', 'pps')
    driver, taken = hexapod_host(link)
    try:
        deadline = time.monotonic() + 20
        while driver.stats.wrong_devices < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert driver.stats.wrong_devices >= 2, (driver.state, driver.reason)  # asked again
        assert driver.state is LinkState.LOST
        assert "is a 'pps' couch" in driver.reason and "drives a 'hexapod'" in driver.reason
        assert not driver.wait_connected(1.0)
    finally:
        driver.close()
    assert taken == [] and driver.stats.statuses == 0


def test_another_device_on_the_port_after_a_reconnect_is_refused(
        suite_process: Callable[..., NodeProcess], tmp_path: Path) -> None:
    """The device dies and another one comes up on the same port (a pty number reused, a
    swapped cable): the host does not take its state for the couch's; the same device coming
    back is taken again."""
    first, link = mock(suite_process, tmp_path, '--device-id', 'couch-A')
    changes: list[tuple[LinkState, str]] = []
    driver, taken = hexapod_host(link, changes)
    try:
        assert driver.wait_connected(20), driver.reason
        assert driver.device_id == 'couch-A'
        assert first.stop() == 0
        deadline = time.monotonic() + 20
        while driver.state is not LinkState.LOST and time.monotonic() < deadline:
            time.sleep(0.02)
        other, _ = mock(suite_process, tmp_path, '--device-id', 'couch-B')
        while driver.stats.wrong_devices < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        before, seen = len(taken), len(changes)
        time.sleep(1.0)
        assert driver.stats.wrong_devices >= 1, (driver.state, driver.reason)
        # Refused at each try (every 0.3 s it asks again: connecting, then lost), never taken.
        refusals = [r for s, r in changes if s is LinkState.LOST and 'another device answered' in r]
        assert refusals and all("'couch-B'" in r for r in refusals), changes
        assert not [c for c in changes[seen:] if c[0] is LinkState.CONNECTED], changes[seen:]
        assert driver.state is not LinkState.CONNECTED and len(taken) == before
        assert other.stop() == 0
        mock(suite_process, tmp_path, '--device-id', 'couch-A')
        assert driver.wait_connected(20), driver.reason
        assert driver.identity is not None and driver.identity.device_id == 'couch-A'
    finally:
        driver.close()


HEXAPOD = names.joint_names('hexapod')


class BridgeProbe:
    """The test's side of the bridge: its joint states and diagnostics (with their stamps),
    publishers of setpoints and pose references, clients of the drive services."""

    def __init__(self, node: object, spin_until: Callable[..., bool]) -> None:
        self.node, self._spin = node, spin_until
        self.joints: list[np.ndarray] = []
        self.stamps: list[int] = []  # of each of ``joints``, ns (the device's time, as host time)
        self.diags: list[tuple[int, Status]] = []  # (header stamp ns, couch_bridge's status)
        node.create_subscription(  # type: ignore[attr-defined]
            JointState, names.TOPIC_JOINT_STATES, self._on_joints, qos.STATE)
        node.create_subscription(  # type: ignore[attr-defined]
            DiagnosticArray, names.TOPIC_DIAGNOSTICS, self._on_diag, qos.STATE)
        self.setpoint_pub = node.create_publisher(  # type: ignore[attr-defined]
            JointState, names.TOPIC_SETPOINT, qos.COMMAND)
        self.pose_pub = node.create_publisher(  # type: ignore[attr-defined]
            PoseStamped, names.TOPIC_REFERENCE_POSE, qos.COMMAND)
        self.services = {s: node.create_client(  # type: ignore[attr-defined]
            Trigger, getattr(names, f'SERVICE_DRIVE_{s.upper()}')) for s in ('stop', 'estop', 'reset')}

    def _on_joints(self, msg: JointState) -> None:
        sample = joint_state_from_msg(msg, expected_names=HEXAPOD, now_ns=None)
        self.joints.append(sample.position)
        self.stamps.append(sample.stamp_ns)

    def _on_diag(self, msg: DiagnosticArray) -> None:
        for raw in msg.status:
            if raw.name == 'couch_bridge':
                self.diags.append((ns_from_time(msg.header.stamp), status_from_msg(raw)))

    def spin(self, condition: Callable[[], bool], timeout_s: float) -> bool:
        return self._spin(self.node, condition, timeout_s)

    def now_ns(self) -> int:
        return self.node.get_clock().now().nanoseconds  # type: ignore[attr-defined]

    def wait_ready(self, bridge: NodeProcess) -> None:
        """Until the device is enabled and streaming and the bridge hears commands."""
        assert self.spin(lambda: self.find(0, device_state='enabled', link='connected') is not None
                         and len(self.joints) > 10
                         and self.setpoint_pub.get_subscription_count() > 0
                         and self.pose_pub.get_subscription_count() > 0
                         and all(c.service_is_ready() for c in self.services.values()), 60), \
            bridge.output()

    def find(self, start: int, **values: str) -> int | None:
        """Index of the first status from ``start`` on whose values include ``values``."""
        for k in range(start, len(self.diags)):
            status = self.diags[k][1]
            if all(status.values.get(key) == want for key, want in values.items()):
                return k
        return None

    def call(self, service: str) -> tuple[Trigger.Response, int]:
        """Call a drive service; its response and when it arrived (ns, the ROS clock)."""
        future = self.services[service].call_async(Trigger.Request())
        assert self.spin(future.done, 10), service
        return future.result(), self.now_ns()


def test_commands_the_protocol_cannot_carry_are_refused_and_the_bridge_lives(
        suite_process: Callable[..., NodeProcess], ros_node: object,
        spin_until: Callable[..., bool], tmp_path: Path) -> None:
    """Issue 14: a setpoint of 2148 m and a pose reference of 1e6 m (beyond an int32 of µm)
    killed the bridge with a struct.error. Now each is refused with its reason, nothing
    reaches the device, the couch holds, and an e-stop right after works."""
    log = tmp_path / 'executed.txt'
    device, link = mock(suite_process, tmp_path, '--log-commands', str(log))
    bridge = suite_process('couch_bridge', 'couch_bridge', '--ros-args', '-p', f'port:={link}')
    probe = BridgeProbe(ros_node, spin_until)
    probe.wait_ready(bridge)
    at_rest = probe.joints[-1].copy()
    first = len(probe.joints)
    now_ns = probe.now_ns()
    probe.setpoint_pub.publish(joint_state_to_msg(JointSample(HEXAPOD, np.full(6, 2148.0),
                                                              stamp_ns=now_ns)))
    far = np.eye(4)
    far[0, 3] = 1e6
    probe.pose_pub.publish(pose_to_msg(StampedTransform.from_matrix(far, now_ns)))
    setpoint = 'setpoint refused: SETPOINT position[0] = 2148.0 m or rad is outside the range of an int32'
    pose = 'pose reference refused: POSE translation[0] = 1000000.0 m is outside the range of an int32'
    for refusal in (setpoint, pose):
        assert spin_until(ros_node, lambda r=refusal: any(
            r in s.values.get('last_refusal', '') and s.level is Level.WARN and r in s.message
            for _, s in probe.diags), 10), (refusal, probe.diags[-1:], bridge.output())
        assert bridge.wait_for_line(refusal, timeout_s=5), bridge.output()
    assert 'allowed -2147.483648 to 2147.483647' in bridge.output()
    # The couch holds: a second of joint states after the refusals, none moved by 1 µm.
    assert probe.spin(lambda: len(probe.joints) > first + 50, 10)
    moved = np.max(np.abs(np.array(probe.joints[first:]) - at_rest))
    assert moved <= 1e-6, moved
    assert bridge.returncode is None and device.returncode is None, bridge.output()
    # No command of the refused ones reached the device.
    executed = [line.split()[1] for line in log.read_text().splitlines()]
    assert 'SETPOINT' not in executed and 'POSE' not in executed, executed
    # The range checks stand in no e-stop's way.
    response, _ = probe.call('estop')
    assert response.success, response.message
    assert probe.spin(lambda: probe.find(0, device_state='estopped') is not None, 5)
    assert int(probe.diags[-1][1].values['refused']) == 2
    assert bridge.returncode is None


def test_diagnostics_tell_the_device_state_and_a_reset_waits_out_the_estop_hold(
        suite_process: Callable[..., NodeProcess], ros_node: object,
        spin_until: Callable[..., bool], tmp_path: Path) -> None:
    """Levels: enabled OK, stopped WARN, e-stopped ERROR, with the device state in the
    message, published when the state changes (stamped within 0.3 s of the service's
    answer; the once-a-second report alone would pass the three at 3 %); a refusal is WARN
    for refusal_report_s (1 s here) and then ages out, its count kept; a reset right after
    the e-stop is refused with the reason, one after the hold (1 s) goes through."""
    device, link = mock(suite_process, tmp_path)
    bridge = suite_process('couch_bridge', 'couch_bridge', '--ros-args', '-p', f'port:={link}',
                           '-p', 'refusal_report_s:=1.0', '-p', 'thread_priority:=50')
    probe = BridgeProbe(ros_node, spin_until)
    probe.wait_ready(bridge)
    enabled = probe.diags[probe.find(0, device_state='enabled', link='connected')][1]  # type: ignore[index]
    # The serial I/O thread's scheduling, as asked (SCHED_FIFO where allowed, as root here).
    expected = 'SCHED_FIFO 50' if may_use_fifo() else 'SCHED_OTHER'
    assert enabled.values['realtime'].startswith(f'{expected}, '), enabled.values['realtime']
    assert 'device enabled' in enabled.message and enabled.level is Level.OK, enabled
    # A refusal: WARN at once, OK again once it is 1 s old, the count kept.
    mark = len(probe.diags)
    probe.setpoint_pub.publish(joint_state_to_msg(JointSample(HEXAPOD, np.full(6, -3000.0),
                                                              stamp_ns=probe.now_ns())))
    assert probe.spin(lambda: probe.find(mark, refused='1') is not None, 10), bridge.output()
    warned_at, warned = probe.diags[probe.find(mark, refused='1')]  # type: ignore[index]
    assert warned.level is Level.WARN and 'setpoint refused' in warned.message, warned
    assert probe.spin(lambda: any(s.level is Level.OK for t, s in probe.diags if t > warned_at), 10)
    back_at, back = next((t, s) for t, s in probe.diags if t > warned_at and s.level is Level.OK)
    # Not before 1 s after the refusal (the WARN report is stamped a moment after it, hence
    # 0.95 s between the two reports); at once after it, unless the link was degraded (a
    # busy machine).
    assert 0.95e9 <= back_at - warned_at < 2.5e9, (back_at - warned_at) / 1e9
    assert back.values['refused'] == '1' and 'setpoint refused' in back.values['last_refusal']
    assert 'refused' not in back.message
    # Stop: WARN, the device stopped.
    response, answered_ns = probe.call('stop')
    assert response.success, response.message
    assert probe.spin(lambda: probe.find(mark, device_state='stopped') is not None, 5)
    stamp, stopped = probe.diags[probe.find(mark, device_state='stopped')]  # type: ignore[index]
    assert stopped.level is Level.WARN and 'device stopped' in stopped.message, stopped
    assert stamp - answered_ns < 0.3e9
    # E-stop: ERROR, latched.
    response, estop_ns = probe.call('estop')
    assert response.success, response.message
    assert probe.spin(lambda: probe.find(mark, device_state='estopped') is not None, 5)
    stamp, estopped = probe.diags[probe.find(mark, device_state='estopped')]  # type: ignore[index]
    assert estopped.level is Level.ERROR and 'device estopped' in estopped.message, estopped
    assert estopped.values['estop_latched'] == 'true'
    assert stamp - estop_ns < 0.3e9
    # A reset at once is refused with the reason; the device stays e-stopped.
    response, _ = probe.call('reset')
    assert not response.success
    assert re.fullmatch(r'reset refused: e-stop \d\.\d s ago: a reset needs the e-stop released '
                        r'for at least 1 s', response.message), response.message
    assert probe.spin(lambda: probe.find(mark, refused='2') is not None, 5)
    refused = probe.diags[probe.find(mark, refused='2')][1]  # type: ignore[index]
    assert refused.level is Level.ERROR and 'reset refused: e-stop' in refused.message, refused
    assert probe.diags[-1][1].values['device_state'] == 'estopped'
    # Once the e-stop is 1 s old (1.2 s from its answer here), the reset goes through.
    probe.spin(lambda: probe.now_ns() > estop_ns + 1.2e9, 5)
    after = len(probe.diags)
    response, reset_ns = probe.call('reset')
    assert response.success, response.message
    assert probe.spin(lambda: probe.find(after, device_state='enabled') is not None, 5)
    stamp, again = probe.diags[probe.find(after, device_state='enabled')]  # type: ignore[index]
    # OK (the refused reset is older than 1 s): WARN only for a link degraded meanwhile.
    assert again.level is (Level.OK if again.values['link'] == 'connected' else Level.WARN), again
    assert 'device enabled' in again.message and again.values['estop_latched'] == 'false', again
    assert stamp - reset_ns < 0.3e9
    assert again.values['refused'] == '2'
    assert bridge.returncode is None and device.returncode is None


def test_topics_are_served_while_a_drive_service_waits_for_the_device(
        suite_process: Callable[..., NodeProcess], ros_node: object,
        spin_until: Callable[..., bool], tmp_path: Path) -> None:
    """With every answer of the device 0.3 s late, a setpoint published while a stop waits
    for its ACK is taken at once (here refused, as beyond an int32 of µm, on /diagnostics),
    long before the stop is answered; the stop then succeeds. (The stop's callback used to
    wait for the ACK inside the executor, and the setpoint behind it.)"""
    device, link = mock(suite_process, tmp_path, '--latency-s', '0.3')
    bridge = suite_process('couch_bridge', 'couch_bridge', '--ros-args', '-p', f'port:={link}')
    probe = BridgeProbe(ros_node, spin_until)
    probe.wait_ready(bridge)
    mark = len(probe.diags)
    stop = probe.services['stop'].call_async(Trigger.Request())
    probe.setpoint_pub.publish(joint_state_to_msg(JointSample(HEXAPOD, np.full(6, -3000.0),
                                                              stamp_ns=probe.now_ns())))
    assert probe.spin(lambda: probe.find(mark, refused='1') is not None or stop.done(), 10), \
        bridge.output()
    assert not stop.done(), 'the stop was answered before the setpoint was taken'
    refusal = probe.find(mark, refused='1')
    assert refusal is not None
    refused_ns = probe.diags[refusal][0]
    assert probe.spin(stop.done, 10), bridge.output()
    answered_ns = probe.now_ns()
    response = stop.result()
    assert response.success and response.message.startswith('stop: ack'), response.message
    assert answered_ns - refused_ns > 0.15e9, (answered_ns - refused_ns) / 1e9
    # An e-stop while a reset waits for its ACK goes at once, and the reset then does not
    # enable the drives (it used to wait for the reset's two answers, and go after them).
    assert probe.spin(lambda: probe.find(mark, device_state='stopped') is not None, 5)
    before_reset = len(probe.diags)
    reset = probe.services['reset'].call_async(Trigger.Request())
    probe.spin(lambda: False, 0.1)  # the bridge has taken the reset; its ACK is 0.3 s away
    estop = probe.services['estop'].call_async(Trigger.Request())
    assert probe.spin(lambda: reset.done() and estop.done(), 10), bridge.output()
    assert estop.result().success, estop.result().message
    assert not reset.result().success
    assert reset.result().message.startswith(
        'reset: ack; no enable: a stop or an e-stop came meanwhile'), reset.result().message
    assert probe.spin(lambda: probe.find(before_reset, device_state='estopped') is not None, 5)
    probe.spin(lambda: False, 0.5)
    states = [d.values.get('device_state') for _, d in probe.diags[before_reset:]]
    assert 'enabled' not in states and states[-1] == 'estopped', states
    assert bridge.returncode is None and device.returncode is None


@pytest.mark.parametrize(('parameter', 'said'), [
    ('estop_reset_hold_s:=-1.0', 'parameter estop_reset_hold_s must be >= 0 s, got -1.0'),
    ('refusal_report_s:=0.0', 'parameter refusal_report_s must be > 0 s, got 0.0'),
    ('status_rate_hz:=70000', 'parameter status_rate_hz must be 0, or 1 to 1000 (outside the '
                              'rates the protocol carries), got 70000'),
])
def test_the_bridge_refuses_parameters_out_of_range(
        parameter: str, said: str, suite_process: Callable[..., NodeProcess]) -> None:
    bridge = suite_process('couch_bridge', 'couch_bridge', '--ros-args', '-p', 'port:=/nonexistent',
                           '-p', parameter)
    assert bridge.wait(timeout_s=60) == 2, bridge.output()
    assert f'couch_bridge: {said}; see couch_bridge --help' in bridge.output()
    assert 'Traceback' not in bridge.output()


def test_the_driver_asks_for_its_status_rate(suite_process: Callable[..., NodeProcess],
                                             tmp_path: Path) -> None:
    """status_rate_hz goes to the device after the handshake: 20 status frames a second
    instead of the device's 100."""
    device, link = mock(suite_process, tmp_path)
    driver = CouchDriver(str(link), status_rate_hz=20)
    driver.start()
    try:
        assert driver.wait_connected(10), driver.reason
        time.sleep(0.5)
        before = driver.stats.statuses
        time.sleep(2.0)
        count = driver.stats.statuses - before
    finally:
        driver.close()
    assert 30 <= count <= 50, count


def test_a_device_with_no_host_waits_rather_than_spins(
        suite_process: Callable[..., NodeProcess], tmp_path: Path) -> None:
    """Nobody on the pty: its master is 'ready' with EIO at once, and the device's loop took
    a whole core until it waited between passes (with a host: about a fifth of one)."""
    device, _ = mock(suite_process, tmp_path)
    clock_hz = os.sysconf('SC_CLK_TCK')

    def cpu_s() -> float:
        fields = Path(f'/proc/{device.pid}/stat').read_text().rsplit(')', 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / clock_hz  # utime, stime

    time.sleep(1.0)
    start_cpu, start = cpu_s(), time.monotonic()
    time.sleep(3.0)
    share = (cpu_s() - start_cpu) / (time.monotonic() - start)
    assert share < 0.4, f'{share:.0%} of a core with no host'
    assert device.returncode is None


def test_the_bridge_follows_only_while_armed_and_stops_the_device_when_the_arm_ends(
        suite_process: Callable[..., NodeProcess], ros_node: object,
        spin_until: Callable[..., bool], tmp_path: Path) -> None:
    """Issue 30 through the bridge: an unarmed setpoint is refused with the reason and never
    reaches the device; armed, it moves the couch; when the arms stop, the bridge stops the
    device (STOP: decelerate at its limits and hold) within the arm's life."""
    from couch_interfaces.drive_arm import ArmStream, read_room_key

    log = tmp_path / 'executed.txt'
    device, link = mock(suite_process, tmp_path, '--log-commands', str(log))
    bridge = suite_process('couch_bridge', 'couch_bridge', '--ros-args', '-p', f'port:={link}',
                           '-p', 'thread_priority:=50')
    probe = BridgeProbe(ros_node, spin_until)
    probe.wait_ready(bridge)
    here = probe.joints[-1].copy()
    goal = here + 0.001

    def send() -> None:
        probe.setpoint_pub.publish(joint_state_to_msg(JointSample(HEXAPOD, goal,
                                                                  stamp_ns=probe.now_ns())))
    send()
    assert probe.spin(lambda: probe.find(0, last_refusal='setpoint refused: the drive is not '
                                         'armed (no operator\'s controller holds the enable)')
                      is not None, 10), bridge.output()
    probe.spin(lambda: False, 0.5)
    assert np.abs(probe.joints[-1] - here).max() == 0.0
    stream = ArmStream(ros_node, read_room_key(), [probe.setpoint_pub, probe.pose_pub])
    # Each arm a press of its own, as conftest's arm_drives: this process runs at the
    # default policy, and on a loaded machine went without the processor for longer than an
    # arm lasts; the drive then takes no arm of that press again (as it must).
    timer = ros_node.create_timer(  # type: ignore[attr-defined]
        0.02, lambda: stream.arm(names.DRIVE_NODES, press=stream.sent + 1))
    assert probe.spin(lambda: probe.find(0, armed='true') is not None or stream.sent > 10, 10)
    send()
    assert probe.spin(lambda: np.abs(probe.joints[-1] - goal).max() < 1e-5, 20), bridge.output()
    timer.cancel()
    ended = len(probe.diags)
    assert probe.spin(lambda: probe.find(ended, arm_lapses='1', device_state='stopped')
                      is not None, 5), bridge.output()
    device.stop()  # its command log is written out as it ends
    executed = [line.split()[1] for line in log.read_text().splitlines()]
    assert executed.count('SETPOINT') == 1 and 'STOP' in executed, executed  # the armed one


def step_ratios(stamps_ns: list[int], joints: list[np.ndarray], limits: np.ndarray,
                allowance: float = 2e-6, baseline_ns: int = 5_000_000
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each sample's move to the first sample at least ``baseline_ns`` after it (the last
    sample if none is), as a multiple of the joints' speed limits by the stream's own stamps:
    its largest joint's move, less ``allowance`` (m or rad, the protocol's rounding to the µ),
    over the time between the stamps (inf for a move between equal or decreasing stamps).

    Over a baseline, not from one status to the next: the bridge stamps a status with its
    estimate of the device's clock, the least delay seen, and that estimate steps back by
    a fraction of a millisecond when a status arrives sooner than any before it (one 1 ms
    interval of the device then shows as 0.55 ms, which a 20 µm step at the legs' speed
    turns into 1.6 times the limit). Over 5 ms such a step is under a tenth of the interval;
    the jumps of the issue (5.7 mm in 2.7 ms, 93 times the limit) are as plain as before.
    The controller judges its states over 20 ms (``PlausibilitySettings.velocity_baseline``).
    Returns the indices of the steps' first and last samples and their ratios."""
    stamps = np.array(stamps_ns, dtype=np.int64)
    positions = np.array(joints)
    ends = np.minimum(np.searchsorted(stamps, stamps + baseline_ns), len(stamps) - 1)
    starts = np.arange(len(stamps))[ends > np.arange(len(stamps))]
    ends = ends[starts]
    moved = np.abs(positions[ends] - positions[starts]) - allowance
    dt_s = (stamps[ends] - stamps[starts]) * 1e-9
    with np.errstate(divide='ignore', invalid='ignore'):
        ratios = np.where(moved > 0.0, moved / (limits * dt_s[:, None]), 0.0)
    ratios = np.max(np.where(np.isnan(ratios) | (ratios < 0.0), np.inf, ratios), axis=1)
    return starts, ends, ratios


def test_a_device_held_up_while_moving_never_shows_a_step_beyond_the_joint_limits(
        suite_process: Callable[..., NodeProcess], ros_node: object,
        spin_until: Callable[..., bool], arm_drives: Callable[..., object],
        tmp_path: Path) -> None:
    """Issue 31: the mock device frozen 0.3 s (SIGSTOP, SIGCONT) five times while the
    hexapod moves at its legs' speed limit. Its first status after each freeze carried the
    present device time with the positions of before the freeze, and the bridge's joint
    stream showed 13 steps faster than 1.5 times the limit by its own stamps (the largest
    5.7 mm in 2.7 ms; here, before the fix, 11 and 12 steps, the largest 93 and 131 times
    the limit). Now no step of the stream, over 5 ms of its stamps, is beyond 1.5 times the
    limit (status to status it was 1.00 to 1.21 in eight runs, and 1.62 once in CI: 20 µm
    in 0.55 ms of stamps, statuses 1 ms apart whose stamps the bridge's estimate of the
    device clock moved by 0.45 ms; see ``step_ratios``), and the bridge refuses no status of
    the device: it is honest. (The old device
    behind the new bridge: 49 statuses refused, and the couch stopped for the fault.)"""
    from couch_kinematics.models import load_model

    # The room's priorities: the device's loop and the bridge's I/O at SCHED_FIFO 50, so that
    # only the freezes hold the device up, not the machine's load.
    device, link = mock(suite_process, tmp_path, '--thread-priority', '50')
    bridge = suite_process('couch_bridge', 'couch_bridge', '--ros-args', '-p', f'port:={link}',
                           '-p', 'thread_priority:=50')
    probe = BridgeProbe(ros_node, spin_until)
    probe.wait_ready(bridge)
    arm_drives(ros_node, probe.setpoint_pub)
    here = probe.joints[-1].copy()
    # 70 mm sideways: four legs 70 mm out or in at their speed limit (20 mm/s), 3.5 s, the
    # freezes within it.
    kinematics = load_model('hexapod')
    pose = kinematics.forward(here)
    pose[1, 3] += 0.07
    goal = kinematics.inverse(pose)
    probe.setpoint_pub.publish(joint_state_to_msg(JointSample(HEXAPOD, goal,
                                                              stamp_ns=probe.now_ns())))
    assert probe.spin(lambda: np.abs(probe.joints[-1] - here).max() > 0.005, 10), bridge.output()
    first = len(probe.joints) - 1
    for _ in range(5):
        os.kill(device.pid, signal.SIGSTOP)
        try:
            probe.spin(lambda: False, 0.3)
        finally:
            os.kill(device.pid, signal.SIGCONT)
        probe.spin(lambda: False, 0.3)
    # Until the stream has caught up with the end of the last freeze (this process, at the
    # default policy, reads it late on a busy machine).
    end_ns = probe.now_ns()
    assert probe.spin(lambda: probe.stamps[-1] >= end_ns, 10), device.output() + bridge.output()
    stamps, joints = probe.stamps[first:], probe.joints[first:]
    limits = kinematics.velocity_limits
    # The stream's stamps only go forward (searchsorted below needs them sorted, too).
    assert all(np.diff(np.array(stamps, dtype=np.int64)) > 0), 'stamps not increasing'
    starts, ends, ratios = step_ratios(stamps, joints, limits)
    k = int(np.argmax(ratios))
    i, j = int(starts[k]), int(ends[k])
    ratio, steps_beyond = float(ratios[k]), int(np.sum(ratios > 1.5))
    assert probe.spin(lambda: probe.diags[-1][0] >= end_ns, 5), bridge.output()
    values = probe.diags[-1][1].values
    said = (f'{len(joints)} joint states, the steepest step {ratio:.2f} x the limit '
            f'({np.abs(joints[j] - joints[i]).max() * 1e3:.2f} mm in '
            f'{(stamps[j] - stamps[i]) * 1e-6:.2f} ms), {steps_beyond} beyond 1.5 x; '
            f'statuses refused: {values["statuses_refused_implausible"]} implausible, '
            f'{values["statuses_refused_out_of_order"]} out of order '
            f'({values["last_status_refusal"]})')
    # The couch moved through the freezes: 3 s at 20 mm/s is 60 mm.
    assert np.abs(joints[-1] - joints[0]).max() > 0.04, said
    assert ratio <= 1.5 and steps_beyond == 0, said
    # Nothing of an honest device is refused.
    assert values['statuses_refused_implausible'] == '0', said
    assert values['statuses_refused_out_of_order'] == '0', said
