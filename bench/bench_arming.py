#!/usr/bin/env python3
"""Arming benchmark (issue 30): how the couch stops when its arm ends, and how it brakes.

Starts ``couch_plant`` (hexapod, joint states at 500 Hz, the room's SCHED_FIFO 50) and
``couch_controller`` (SCHED_FIFO 40) as their own processes, holds the enable from this
process and, for each try, starts a 30 mm correction and stops it at speed, one way per try:

- ``arm_expiry``: the controller frozen (SIGSTOP): no arm reaches the drive any more, its
  last one expires and the drive brakes. Measured from the arrival of the last arm here: to
  the drive's report of the lapse (target 0.1 s), to the onset of braking (the fastest leg
  below 98 % of its speed; target 0.1 s plus the time the other stops take to begin), and
  from there to rest (target: within 10 % of the other stops' median), which is the issue's
  "within 100 ms plus the braking time from the speed at expiry";
- ``enable_release``: the operator lets go of the enable;
- ``stop``: ``/couch/stop``;
- ``drive_stop_reset``: the drive's own stop and reset, back to back.

For each it reports the peak deceleration of every base leg (from the plant's own joint
velocities and stamps) as a multiple of the leg's acceleration limit (the geometry file's
``joint_limits``; target <= 1.1) and the time to rest. JSON on stdout; exit 0 when every
target is met, 1 otherwise.

    .venv/bin/python bench/bench_arming.py [--tries 5]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import time
from typing import Any

import numpy as np

KINDS = ('arm_expiry', 'enable_release', 'stop', 'drive_stop_reset')
#: At rest: every joint slower than 1 % of its speed limit (0.2 mm/s for the hexapod's legs:
#: the braking reference is at rest long before the legs' position loops have settled to
#: nothing), for REST_SAMPLES samples in a row (50 ms).
REST_FRACTION = 0.01
REST_SAMPLES = 25
#: Braking has begun once the fastest leg is below this fraction of its speed at the stop.
ONSET_FRACTION = 0.98
#: How far into the move the stop comes, s (the legs cruise by then).
STOP_AFTER_S = 0.9
DECEL_TARGET = 1.1


def main() -> int:  # noqa: PLR0915 - one procedure, told in order
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--tries', type=int, default=5, help='tries of each kind')
    args = parser.parse_args()

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from geometry_msgs.msg import TransformStamped
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState
    from std_srvs.srv import SetBool, Trigger

    from couch_interfaces import names, qos
    from couch_interfaces.conversions import StampedTransform, status_from_msg, transform_to_msg
    from couch_interfaces.environment import suite_environment
    from couch_interfaces.processes import NodeProcess, find_executable
    from couch_kinematics.models import load_model
    from couch_kinematics.poses import pose_from_correction

    model = load_model('hexapod')
    limits = np.asarray(model.acceleration_limits, dtype=float)
    rest_speed = REST_FRACTION * np.asarray(model.velocity_limits, dtype=float)
    env = suite_environment()
    env.setdefault('ROS_DOMAIN_ID', str(70 + os.getpid() % 10))
    os.environ['ROS_DOMAIN_ID'] = env['ROS_DOMAIN_ID']
    plant = NodeProcess('plant', [find_executable('couch_sim', 'couch_plant'), '--ros-args',
                                  '-p', 'model:=hexapod', '-p', 'publish_rate_hz:=500.0',
                                  '-p', 'busy_wait_s:=0.0', '-p', 'thread_priority:=50'],
                        env=env, echo=None)
    controller = NodeProcess('controller', [
        find_executable('couch_controller', 'couch_controller'), '--ros-args',
        '-p', 'model:=hexapod', '-p', 'thread_priority:=40', '-p', 'following_error_m:=0.05'],
        env=env, echo=None)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=int(env['ROS_DOMAIN_ID']))
    node = rclpy.create_node('bench_arming_probe', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    joints: list[tuple[float, int, np.ndarray, np.ndarray]] = []  # arrival, stamp, q, v
    arms: list[float] = []
    statuses: list[Any] = []
    plant_reports: list[tuple[float, Any]] = []  # arrival, status

    def on_joints(msg: JointState) -> None:
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        joints.append((time.monotonic(), stamp, np.array(msg.position), np.array(msg.velocity)))

    node.create_subscription(JointState, names.TOPIC_JOINT_STATES, on_joints, qos.STATE)
    node.create_subscription(DiagnosticStatus, names.TOPIC_DRIVE_ARM,
                             lambda _m: arms.append(time.monotonic()), qos.COMMAND)
    node.create_subscription(DiagnosticStatus, names.TOPIC_CORRECTION_STATUS,
                             lambda m: statuses.append(status_from_msg(m)), qos.LATCHED_STATUS)
    node.create_subscription(DiagnosticArray, names.TOPIC_DIAGNOSTICS, lambda m: plant_reports.extend(
        (time.monotonic(), status_from_msg(s)) for s in m.status if s.name == 'couch_plant'),
        qos.STATE)
    requests = node.create_publisher(TransformStamped, names.TOPIC_CORRECTION_REQUEST, qos.COMMAND)
    enable = node.create_client(SetBool, names.SERVICE_ENABLE)
    calls = {s: node.create_client(Trigger, s) for s in (
        names.SERVICE_STOP, names.SERVICE_DRIVE_STOP, names.SERVICE_DRIVE_RESET)}
    holding = [False]
    last_press = [0.0]

    def spin(condition: Any, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not condition():
            if time.monotonic() > deadline:
                return False
            if holding[0] and time.monotonic() - last_press[0] > 0.1:
                enable.call_async(SetBool.Request(data=True))
                last_press[0] = time.monotonic()
            executor.spin_once(timeout_sec=0.002)
        return True

    def press(on: bool) -> None:
        future = enable.call_async(SetBool.Request(data=on))
        last_press[0] = time.monotonic()
        spin(future.done, 5.0)

    def motion() -> str:
        moves = [s for s in statuses if s.name == names.STATUS_MOTION]
        return moves[-1].values.get('to', '') if moves else ''

    def at_rest_since(start: int) -> int | None:
        """The index of the first sample of REST_SAMPLES at rest after ``start``."""
        resting = [bool(np.all(np.abs(v) < rest_speed)) for _, _, _, v in joints[start:]]
        run = 0
        for k, still in enumerate(resting):
            run = run + 1 if still else 0
            if run == REST_SAMPLES:
                return start + k - REST_SAMPLES + 1
        return None

    results: dict[str, list[dict[str, float]]] = {k: [] for k in KINDS}
    problems: list[str] = []
    try:
        if not spin(lambda: requests.get_subscription_count() > 0 and len(joints) > 10
                    and enable.service_is_ready(), 60):
            raise RuntimeError('the room did not come up:\n' + controller.output() + plant.output())
        sign = 1.0
        for kind in [k for k in KINDS for _ in range(args.tries)]:
            press(False)
            holding[0] = True
            press(True)
            if not spin(lambda: motion() == 'idle', 10):
                problems.append(f'{kind}: not idle after a press ({motion()})')
                continue
            stamp = node.get_clock().now().nanoseconds
            requests.publish(transform_to_msg(StampedTransform.from_matrix(
                pose_from_correction([0.0, 0.03 * sign, 0.0], [0.0, 0.0, 0.0]), stamp)))
            sign = -sign
            spin(lambda: motion() == 'moving', 5)
            spin(lambda: False, STOP_AFTER_S)
            start = len(joints)
            lapses = max((int(st.values.get('arm_lapses', '0')) for _, st in plant_reports),
                         default=0)
            if kind == 'arm_expiry':
                os.kill(controller.pid, signal.SIGSTOP)
            elif kind == 'enable_release':
                holding[0] = False
                enable.call_async(SetBool.Request(data=False))
            elif kind == 'stop':
                calls[names.SERVICE_STOP].call_async(Trigger.Request())
            else:
                calls[names.SERVICE_DRIVE_STOP].call_async(Trigger.Request())
                calls[names.SERVICE_DRIVE_RESET].call_async(Trigger.Request())
            t_event = time.monotonic()
            try:
                spin(lambda start=start: at_rest_since(start) is not None, 5.0)
                last_arm = arms[-1] if arms else t_event  # none arrive while it is frozen
            finally:
                if kind == 'arm_expiry':
                    os.kill(controller.pid, signal.SIGCONT)
            rest = at_rest_since(start)
            if rest is None:
                problems.append(f'{kind}: not at rest within 5 s')
                continue
            window = joints[start - 1:rest + 1]
            stamps = np.array([s for _, s, _, _ in window], dtype=float) * 1e-9
            v = np.array([q for _, _, _, q in window])
            dv = np.diff(v, axis=0) / np.diff(stamps)[:, None]
            # Deceleration: acceleration against the motion (speed falling).
            against = -np.sign(v[:-1]) * dv
            peak = float(np.max(np.max(against, axis=0) / limits))
            speed = np.abs(joints[start][3])
            braking_s = float(np.max(speed / limits))
            fastest = float(speed.max())
            onset = next((t for t, _, _, q in joints[start:rest + 1]
                          if float(np.abs(q).max()) < ONSET_FRACTION * fastest), None)
            onset = joints[rest][0] if onset is None else onset
            row = {'peak_deceleration_x_limit': peak,
                   'event_to_braking_s': onset - t_event,
                   'braking_to_rest_s': joints[rest][0] - onset,
                   'speed_at_stop_mm_s': float(speed.max() * 1e3),
                   'braking_time_s': braking_s,
                   'event_to_rest_s': joints[rest][0] - t_event}
            if kind == 'arm_expiry':
                row['last_arm_to_rest_s'] = joints[rest][0] - last_arm
                row['last_arm_to_braking_s'] = onset - last_arm
                lapse = next((t for t, status in plant_reports if t > last_arm
                              and int(status.values.get('arm_lapses', '0')) > lapses), None)
                row['last_arm_to_lapse_report_s'] = (lapse - last_arm) if lapse else float('nan')
            results[kind].append(row)
            spin(lambda: False, 0.3)
            holding[0] = False
            press(False)
    finally:
        node.destroy_node()
        context.try_shutdown()
        controller.stop()
        plant.stop()

    summary: dict[str, Any] = {'tries': args.tries, 'kinds': {}, 'problems': problems}
    for kind, rows in results.items():
        if not rows:
            continue
        peaks = [r['peak_deceleration_x_limit'] for r in rows]
        entry: dict[str, Any] = {'count': len(rows), 'peak_deceleration_x_limit_max': max(peaks),
                                 'speed_at_stop_mm_s_median': float(np.median(
                                     [r['speed_at_stop_mm_s'] for r in rows])),
                                 'event_to_rest_s_max': max(r['event_to_rest_s'] for r in rows),
                                 'event_to_braking_s_median': float(np.median(
                                     [r['event_to_braking_s'] for r in rows])),
                                 'braking_to_rest_s_median': float(np.median(
                                     [r['braking_to_rest_s'] for r in rows]))}
        entry['decel_target_met'] = max(peaks) <= DECEL_TARGET
        summary['kinds'][kind] = entry
    expiry = results['arm_expiry']
    others = [r for k in KINDS[1:] for r in results[k]]
    if expiry and others:
        # The arm's end is the drive's own category-2 stop, begun within 0.1 s of the last
        # arm: the lapse reported within 0.1 s (and the 5 ms its report takes here), braking
        # begun within 0.1 s plus the time a stop takes to begin (the other kinds' median),
        # and from there to rest as long as theirs (within 10 %).
        entry = summary['kinds']['arm_expiry']
        for key in ('last_arm_to_lapse_report_s', 'last_arm_to_braking_s', 'last_arm_to_rest_s',
                    'braking_to_rest_s'):
            values = [r[key] for r in expiry]
            entry[f'{key}_median'] = float(np.median(values))
            entry[f'{key}_max'] = float(np.max(values))
        begin_s = float(np.median([r['event_to_braking_s'] for r in others]))
        braking_s = float(np.median([r['braking_to_rest_s'] for r in others]))
        entry['stops_event_to_braking_s_median'] = begin_s
        entry['stops_braking_to_rest_s_median'] = braking_s
        entry['lapse_target_met'] = entry['last_arm_to_lapse_report_s_max'] <= 0.1 + 0.005
        entry['braking_target_met'] = entry['last_arm_to_braking_s_max'] <= 0.1 + begin_s + 0.005
        entry['rest_target_met'] = entry['braking_to_rest_s_median'] <= 1.1 * braking_s
    met = not problems and all(
        e.get('decel_target_met', True) and e.get('rest_target_met', True)
        and e.get('lapse_target_met', True) and e.get('braking_target_met', True)
        for e in summary['kinds'].values())
    summary['targets_met'] = met
    print(json.dumps(summary, indent=2))
    return 0 if met else 1


if __name__ == '__main__':
    raise SystemExit(main())
