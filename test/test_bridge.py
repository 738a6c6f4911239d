"""couch_bridge over a real pseudo-terminal with couch_mock_device.

Handshake and a correction through the bridge; bit errors at 1e-4 over ten minutes' worth of
traffic with every command executed exactly once and nothing corrupted acted on; host
silence stops the couch; a disconnect and a reconnect recover with no process restarted.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import JointState

from couch_bridge.driver import CouchDriver
from couch_bridge.messages import FAULT_HEARTBEAT, DeviceState, T, joints_payload
from couch_interfaces import names, qos
from couch_interfaces.conversions import status_from_msg
from couch_interfaces.processes import NodeProcess

SETTLED = re.compile(r'settled: residual ([\d.]+) mm, ([\d.]+)°')


def mock(suite_process: Callable[..., NodeProcess], tmp_path: Path, *args: str) -> tuple[NodeProcess, Path]:
    link = tmp_path / 'couch_tty'
    device = suite_process('couch_bridge', 'couch_mock_device', '--port-link', str(link), *args)
    assert device.wait_for_line('couch on', timeout_s=30), device.output()
    return device, link


def test_handshake_and_a_correction_through_the_bridge(
        suite_process: Callable[..., NodeProcess], tmp_path: Path) -> None:
    device, link = mock(suite_process, tmp_path)
    bridge = suite_process('couch_bridge', 'couch_bridge', '--ros-args', '-p', f'port:={link}')
    controller = suite_process('couch_controller', 'couch_controller')
    assert bridge.wait_for_line('link connected: hexapod;couch-mock-1', timeout_s=30), bridge.output()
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
    device, link = mock(suite_process, tmp_path, '--model', 'pps', '--ber', '1e-4',
                        '--baud', '2000000', '--status-rate-hz', '500', '--log-commands', str(log))
    # What this test is about is framing and exactly-once execution, not link loss (the
    # disconnect test is): a generous link timeout keeps a busy machine's pause of either
    # process from being taken for a lost device and failing every command in flight.
    driver = CouchDriver(str(link), 2_000_000, ack_timeout_s=0.05, retries=20,
                         link_timeout_s=3.0)
    driver.start()
    try:
        assert driver.wait_connected(10), driver.reason
        assert driver.command(T.ENABLE, b'\x01').wait(5) == 'ack'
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
        assert all(c.wait(5) == 'ack' for c in commands), [c.outcome for c in commands if not c.ok][:5]
        statuses = driver.stats.statuses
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


def test_host_silence_stops_the_couch(suite_process: Callable[..., NodeProcess],
                                      tmp_path: Path) -> None:
    """The device stops the couch when the host is silent for 0.5 s: at rest within 1 s of the
    host's last frame (0.5 s, then braking at the acceleration limit, 0.5 s from 50 mm/s)."""
    device, link = mock(suite_process, tmp_path, '--model', 'pps')
    driver = CouchDriver(str(link))
    driver.start()
    assert driver.wait_connected(10)
    assert driver.command(T.ENABLE, b'\x01').wait(5) == 'ack'
    assert driver.command(T.SETPOINT, joints_payload(np.array([0.2, 0, 0, 0, 0, 0]))).wait(5) == 'ack'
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
        time.sleep(0.2)
        status = again.latest
        assert status is not None
        assert status.state is DeviceState.FAULT and status.faults & FAULT_HEARTBEAT
        assert abs(status.velocities[0]) < 1e-4  # at rest
        assert status.positions[0] < 0.2 - 0.05  # stopped short of the target
        assert time.monotonic() - silent_at < 3.0
        # Reset clears the fault and the couch accepts setpoints again.
        assert again.command(T.RESET).wait(5) == 'ack'
        assert again.command(T.ENABLE, b'\x01').wait(5) == 'ack'
        assert again.command(T.SETPOINT, joints_payload(np.zeros(6))).wait(5) == 'ack'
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
    assert spin_until(node, lambda: 'connected' in links, 20), bridge.output()
    assert spin_until(node, lambda: 'lost' in links, 15), bridge.output() + device.output()
    lost_at = len(links)
    assert spin_until(node, lambda: 'connected' in links[lost_at:], 20), bridge.output()
    back = time.monotonic()
    assert spin_until(node, lambda: joints and joints[-1] > back + 0.5, 10)
    assert 'back on' in device.output()
    assert bridge.returncode is None and device.returncode is None  # nothing restarted

