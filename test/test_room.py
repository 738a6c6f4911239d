"""The treatment room end to end: the demo scenario (bridge and plant) and a device failure.

Each test runs the suite as a user does, through ``couch_demo`` or ``couch_room``, and then
checks what they left: the result, the bag (every expected topic, plausible counts) and
that no process of the room is still running.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from rosbags.highlevel import AnyReader

from couch_interfaces.environment import suite_environment
from couch_interfaces.processes import NodeProcess, processes_with_environment
from couch_interfaces.statuses import StatusName
from couch_sim.bags.trace_to_bag import write_trace_bag
from couch_sim.bags.traces import load_trace

SHIPPED_TRACE = (Path(__file__).resolve().parents[1] / 'couch_sim' / 'couch_sim' / 'room' / 'traces'
                 / 'LiverTraj_RegularBreathing70s_robot.txt')
TRACE_S = 15.0
#: The rooms of this module run one at a time (one xdist worker: ``--dist loadgroup``): two
#: rooms at once are some twelve processes, most of them real-time in the room, which on two
#: cores beside the rest of the suite starved each other's loops (the drive faulted, the
#: operator's enable lapsed).
pytestmark = pytest.mark.xdist_group('room')


def room_processes() -> list[tuple[int, str]]:
    """Processes of this test worker's ROS environment other than the test itself.

    The room's nodes are grandchildren of the test (the demo or the launcher starts them),
    so the leaked-child check of conftest would not see one that was left behind: they are
    found by this worker's unique ROS_LOG_DIR in their environment.
    """
    return processes_with_environment('ROS_LOG_DIR', os.environ['ROS_LOG_DIR'])


def bag_counts(bag: Path) -> tuple[dict[str, int], dict[str, list[int]]]:
    """Messages per topic, and the log times (ns) of every message per topic."""
    counts: dict[str, int] = {}
    times: dict[str, list[int]] = {}
    with AnyReader([bag]) as reader:
        for connection, stamp, _ in reader.messages():
            counts[connection.topic] = counts.get(connection.topic, 0) + 1
            times.setdefault(connection.topic, []).append(stamp)
    return counts, times


@pytest.mark.long
@pytest.mark.parametrize('hardware', ['bridge'])
def test_room_scenario_corrects_tracks_records_and_reports(tmp_path: Path, hardware: str) -> None:
    out = tmp_path / 'demo'
    demo = Path(sys.executable).parent / 'couch_demo'
    result = subprocess.run(
        [str(demo), '--scenario', 'room', '--hardware', hardware, '--trace-s', str(TRACE_S),
         '--out', str(out)],
        env=suite_environment(), capture_output=True, text=True, timeout=300, check=False)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    assert not room_processes(), room_processes()
    summary = json.loads((out / 'result.json').read_text())
    # The verification image is within the imaging node's tolerance, and so is the truth.
    assert summary['setup_residual_mm'] <= 0.5 and summary['setup_residual_deg'] <= 1.0, output
    # The truth is off by the imaging noise of the image the correction came from (0.25° sd
    # per axis): within the tolerance too.
    assert summary['setup_true_residual_mm'] <= 0.5, output
    assert summary['setup_true_residual_deg'] <= 1.0, output
    assert 1 <= summary['corrections'] <= 3
    # Tracking in three directions with the pattern predictor; its library fills in the
    # first seconds, so a short trace reduces less than a long one does.
    assert summary['e_rms_static_mm'] > 2.0
    assert summary['reduction'] >= 0.5, output
    for line in ('setup residual', 'tracking e_RMS', 'bag:', 'report and plots:'):
        assert line in output
    for plot in summary['plots']:
        assert Path(plot).is_file()
    counts, _ = bag_counts(Path(summary['bag']))
    duration_s = TRACE_S
    expected = {  # topic: fewest messages that are plausible for the scenario
        '/couch/joint_states': 100 * duration_s,  # 100 Hz (plant, device) over setup and trace
        '/couch/table_top_pose': 100 * duration_s,
        '/couch/reference_pose': 50 * duration_s,  # the controller's tracking references
        '/patient/tumor_position': 4.5 * duration_s,  # 5 Hz trace
        '/couch/tracking_error': 4.5 * duration_s,
        '/couch/correction_request': 1,
        '/couch/correction_status': 2,  # accepted, settled
        '/couch/setpoint': 1,
        '/diagnostics': duration_s,
    }
    for topic, least in expected.items():
        assert counts.get(topic, 0) >= least, (topic, counts)
    # A request the controller refused for the couch's state (one correction per press: the
    # operator had not pressed the enable again yet) is asked again: it does not count.
    assert counts['/couch/correction_request'] >= summary['corrections']
    assert counts['/patient/tumor_position'] <= 5.5 * duration_s


@pytest.mark.long
def test_losing_the_device_mid_tracking_stops_the_couch_and_the_room(
        tmp_path: Path, suite_process: Callable[..., NodeProcess],
        ros_node: object, spin_until: Callable[..., bool]) -> None:
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import Vector3Stamped
    from std_srvs.srv import SetBool

    from couch_interfaces import names, qos
    from couch_interfaces.conversions import status_from_msg

    trace_bag = tmp_path / 'trace'
    write_trace_bag(load_trace(SHIPPED_TRACE, 'kim'), trace_bag, time.time_ns())
    bag = tmp_path / 'room'
    room = suite_process('couch_sim', 'couch_room', '--hardware', 'bridge', '--no-imaging',
                         '--record', str(bag), '--replay', str(trace_bag), '--grace-s', '3')
    node = ros_node
    errors: list[float] = []
    states: list[tuple[str, dict[str, str]]] = []
    node.create_subscription(Vector3Stamped, names.TOPIC_TRACKING_ERROR,
                             lambda m: errors.append(time.monotonic()), qos.STATE)

    def on_diag(msg: DiagnosticArray) -> None:
        for raw in msg.status:
            s = status_from_msg(raw)
            states.append((s.name, dict(s.values, _level=str(int(s.level)), _message=s.message)))

    node.create_subscription(DiagnosticArray, names.TOPIC_DIAGNOSTICS, on_diag, qos.STATE)
    enable = node.create_client(SetBool, names.SERVICE_ENABLE)
    last = [0.0]

    def hold_enable() -> None:
        if enable.service_is_ready() and time.monotonic() - last[0] > 0.15:
            enable.call_async(SetBool.Request(data=True))
            last[0] = time.monotonic()

    # Tracking runs: tracking errors arrive for a few seconds.
    assert spin_until(node, lambda: (hold_enable(), len(errors) >= 25)[1], 90), room.output()
    device_pid, link = None, None
    for line in room.output().splitlines():
        if 'started couch_mock_device (pid' in line:
            device_pid = int(line.rsplit('pid', 1)[1].strip(' )'))
        if 'couch_mock_device' in line and ' couch on ' in line:
            link = Path(line.split(' couch on ', 1)[1].split(' (', 1)[0])
    assert device_pid and link is not None and link.is_symlink(), room.output()
    # The port goes with the device, as a pulled cable's does (first: the bridge has it open
    # already). Left behind, the link would point to a pseudo-terminal number the kernel
    # gives the next one opened: another test's mock device, which this room's bridge,
    # retrying the link, would then greet and leave faulted for host silence (a loaded
    # run's bridge tests failed so).
    link.unlink()
    killed_at = time.time_ns()
    os.kill(device_pid, signal.SIGKILL)
    # The bridge reports the loss and the controller stops the motion.
    lost = lambda: any(n == 'couch_bridge' and v.get('link') == 'lost' for n, v in states)  # noqa: E731
    assert spin_until(node, lambda: (hold_enable(), lost())[1], 10), room.output()
    assert room.wait(timeout_s=30) == 1, room.output()
    text = room.output()
    assert 'couch_mock_device killed by signal 9; shutting the room down' in text, text
    assert 'stopped (couch_mock_device died); every process ended' in text, text
    assert not room_processes(), room_processes()
    # The recorder kept recording after the device was gone, and the bag holds the loss and
    # the controller's reaction.
    counts, times = bag_counts(bag)
    assert max(times['/diagnostics']) > killed_at + 1_000_000_000, 'recording stopped at the kill'
    with AnyReader([bag]) as reader:
        connections = [c for c in reader.connections if c.topic == names.TOPIC_DIAGNOSTICS]
        after = []
        lost_at = []  # header stamps of the bridge's reports of the lost link
        for connection, stamp, raw in reader.messages(connections=connections):
            if stamp > killed_at:
                msg = reader.deserialize(raw, connection.msgtype)
                after += [(s.name, s.message, {kv.key: kv.value for kv in s.values})
                          for s in msg.status]
                if any(s.name == 'couch_bridge' and {kv.key: kv.value for kv in s.values}
                       .get('link') == 'lost' for s in msg.status):
                    lost_at.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
        connections = [c for c in reader.connections if c.topic == names.TOPIC_JOINT_STATES]
        joint_stamps = []
        for connection, _, raw in reader.messages(connections=connections):
            header = reader.deserialize(raw, connection.msgtype).header
            joint_stamps.append(header.stamp.sec * 10**9 + header.stamp.nanosec)
    assert lost_at, after
    # Nothing measured is invented once the device is gone: the bridge's last joint state
    # came before it declared the link lost (on wall time, the device's last status frames
    # can still be in the line's buffers when the kill lands).
    assert max(joint_stamps) <= min(lost_at), 'joint states after the link was lost'
    motion = [values for name, _, values in after if name == StatusName.MOTION]
    assert motion and motion[-1].get('state') in ('fault', 'stopped', 'disabled'), motion


def test_ctrl_c_while_the_nodes_start_is_a_clean_stop(
        suite_process: Callable[..., NodeProcess]) -> None:
    """Ctrl-C a moment after the room started its nodes (still importing, on a busy machine):
    everything ends, exit 0, and nobody prints a traceback."""
    room = suite_process('couch_sim', 'couch_room', '--hardware', 'bridge', '--no-imaging')
    assert room.wait_for_line('started couch_controller', timeout_s=60), room.output()
    os.killpg(room.pid, signal.SIGINT)
    assert room.wait(timeout_s=60) == 0, room.output()
    assert 'Traceback' not in room.output(), room.output()
    assert not room_processes(), room_processes()


def test_a_recorder_whose_disk_fills_stops_the_room_when_asked(
        small_tmpfs: Path, suite_process: Callable[..., NodeProcess]) -> None:
    """--stop-on-recorder-failure: the recorder's failed write (a real full disk) is reported
    with its reason and counts, and the room shuts down as when a node dies."""
    import shutil

    import yaml

    # About 250 kB left: the plant's 100 Hz states fill it within seconds.
    with (small_tmpfs / 'filler').open('wb') as f:
        f.write(b'\0' * (shutil.disk_usage(small_tmpfs).free - 250_000))
    bag = small_tmpfs / 'bag'
    room = suite_process('couch_sim', 'couch_room', '--hardware', 'plant', '--no-imaging',
                         '--no-controller', '--record', str(bag), '--stop-on-recorder-failure',
                         '--grace-s', '0.5')
    assert room.wait(timeout_s=60) == 1, room.output()[-3000:]
    text = room.output()
    reported = [line for line in text.splitlines()
                if line.startswith('couch_room: couch_record exited with code 3: recording failed:')]
    assert reported and 'No space left on device' in reported[0], text[-3000:]
    assert reported[0].endswith('; shutting the room down in 0.5 s'), reported[0]
    assert 'stopped (couch_record died); every process ended' in text, text[-2000:]
    assert not room_processes(), room_processes()
    # What the recorder says it kept is what the bag holds.
    recorded = int(reported[0].split(' recorded in ')[0].rsplit(' ', 1)[1])
    info = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    counts, _ = bag_counts(bag)
    assert info['message_count'] == recorded == sum(counts.values()) > 0, (info, counts)
