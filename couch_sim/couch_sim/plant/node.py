"""``couch_plant``: the simulated couch in real time, 1 kHz, behind the suite's topics.

A dedicated thread steps the plant core (``couch_sim.plant.core``): it sleeps until shortly
before each 1 ms deadline and then waits actively (the rclpy timer alone is not precise
enough), so simulated time advances exactly 1 ms a step. Steps that come late (a stall of
the virtual machine, a long callback) are caught up at once and counted; none is skipped,
so no simulated time is lost. Joint states and the table-top pose are published every
1000/``publish_rate_hz`` steps; ``/diagnostics`` reports the step rate, wake-up lateness
and late steps every second.

Inputs are validated by couch_interfaces and the kinematics; a refused setpoint or pose
reference is logged and reported on ``/diagnostics`` and the couch holds its reference.
``/couch/drive/stop`` decelerates within the acceleration limits and holds, ``/couch/drive/estop``
brakes at once, ``/couch/drive/reset`` clears either (a stop's braking goes on); while stopped or
e-stopped, references are refused.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from couch_interfaces import names, qos
from couch_interfaces.collector import CollectorWatch, freeze_startup_heap
from couch_interfaces.conversions import (
    JointSample,
    Level,
    StampedTransform,
    Status,
    joint_state_from_msg,
    joint_state_to_msg,
    pose_from_msg,
    pose_to_msg,
    status_to_msg,
    time_from_ns,
)
from couch_interfaces.drive_arm import ROOM_KEY_PARAMETER, DriveGate, read_room_key
from couch_interfaces.drive_resets import ResetCount
from couch_interfaces.errors import ContractError
from couch_interfaces.estop import EstopLatch
from couch_interfaces.node_support import CouchNode, declare_parameters, run_node
from couch_interfaces.pacing import Pacer
from couch_interfaces.params import NodeHelp, ParameterSpec
from couch_interfaces.realtime import (
    RealtimePolicy,
    make_process_realtime,
    realtime_parameters,
    request_from_parameters,
)
from couch_sim.errors import PlantError
from couch_sim.plant.core import Plant, PlantMode, PlantParameters

#: The pacing thread's default active wait before each deadline, s (see
#: ``couch_interfaces.pacing.Pacer``).
BUSY_WAIT_S = 380e-6
#: Python's thread switch interval in the node, s (default 5 ms).
GIL_SWITCH_INTERVAL_S = 0.0001
#: How long a refused command raises the diagnostics level to WARN, s.
REFUSAL_NEWS_S = 5.0
#: Refusals are logged at most this often (the rest summed up in the next line), s.
REFUSAL_LOG_S = 1.0
#: The plant's modes as the drive states the controller follows.
DRIVE_STATES = {PlantMode.RUNNING: names.DriveState.RUNNING,
                PlantMode.STOPPED: names.DriveState.STOPPED,
                PlantMode.ESTOPPED: names.DriveState.ESTOP}


PARAMETERS = (
    ParameterSpec('model', 'hexapod', 'couch model', choices=names.MODEL_NAMES),
    ParameterSpec('params_file', '', 'plant parameter YAML (empty: the packaged one of the '
                  'model)'),
    # The controller's rate by default: it reads the state once per 10 ms tick, and each
    # message costs every Python subscriber an executor wake-up (at 250 Hz an idle
    # controller took 32 % of a core, at 100 Hz 18 %).
    ParameterSpec('publish_rate_hz', 100.0, 'joint state and table-top pose publishing rate',
                  unit='Hz', exclusive_minimum=0.0, maximum=1000.0),
    ParameterSpec('publish_clock', False, 'publish the simulated time on /clock'),
    ParameterSpec('max_command_age_s', 0.5, 'oldest accepted setpoint or pose reference stamp',
                  unit='s', exclusive_minimum=0.0, read_only=False, tightens='down'),
    ParameterSpec('estop_reset_hold_s', 1.0, 'a reset sooner than this after an e-stop is '
                  'refused (a released-button check)', unit='s', minimum=0.0),
    ParameterSpec('busy_wait_s', BUSY_WAIT_S, 'under the default policy the stepping thread '
                  'waits actively for this long before each step (punctual steps on a core of '
                  'its own, at that share of the core); 0 sleeps only; under SCHED_FIFO it '
                  'always sleeps only', unit='s', minimum=0.0, maximum=1e-3),
    ROOM_KEY_PARAMETER,
    *realtime_parameters('stepping thread'),
)

HELP = NodeHelp(
    'couch_plant',
    'The simulated couch (couch_sim.plant.core: drives, PID, mechanics) stepped in real time at '
    '1 kHz behind the suite\'s topics: takes /couch/setpoint and /couch/reference_pose, '
    'publishes /couch/joint_states and /couch/table_top_pose, serves /couch/drive/stop, '
    '/couch/drive/estop and /couch/drive/reset, and reports step rate, lateness and refusals '
    'on /diagnostics.',
    PARAMETERS,
    'couch_plant --ros-args -p model:=pps -p publish_rate_hz:=500.0',
)


class PlantNode(CouchNode):
    """Runs the plant in real time and speaks the suite's topics and services."""

    def __init__(self) -> None:
        super().__init__('couch_plant')
        p = declare_parameters(self, PARAMETERS, on_change=self.on_parameters)
        model, params_file, rate = p['model'], p['params_file'], p['publish_rate_hz']
        self.publish_clock = p['publish_clock']
        self.max_age_s = p['max_command_age_s']
        self.latch = EstopLatch(p['estop_reset_hold_s'])
        self.resets = ResetCount.start()  # reported beside the drive state
        try:
            params = PlantParameters.load(params_file or None, model)
        except PlantError as err:
            raise ContractError(str(err)) from err
        self.plant = Plant(params)
        # Before any endpoint: a drive refuses to start on a key others can read.
        key = read_room_key(p['room_key_file'])
        self.model = params.model
        self.joint_names = names.joint_names(self.model)
        self.step_ns = int(round(params.step_s * 1e9))
        self.publish_every = max(1, int(round(1000.0 / rate)))
        self.lock = threading.Lock()
        self.accepted = 0
        self.refused = 0
        self.last_refusal = ''
        self.last_refusal_s = -math.inf  # monotonic
        self.refused_unreported = 0  # refusals not logged yet
        self.refusal_logged_s = -math.inf  # monotonic

        self.state_pub = self.create_publisher(JointState, names.TOPIC_JOINT_STATES, qos.STATE)
        self.pose_pub = self.create_publisher(PoseStamped, names.TOPIC_TABLE_TOP_POSE, qos.STATE)
        self.diag_pub = self.create_publisher(DiagnosticArray, names.TOPIC_DIAGNOSTICS, qos.STATE)
        self.clock_pub = self.create_publisher(Clock, names.TOPIC_CLOCK, qos.STATE) \
            if self.publish_clock else None
        self.create_subscription(JointState, names.TOPIC_SETPOINT, self.on_setpoint, qos.COMMAND)
        self.create_subscription(PoseStamped, names.TOPIC_REFERENCE_POSE, self.on_pose,
                                 qos.COMMAND)
        # The e-stop first: rclpy's executor serves the services that are ready at once in
        # the order they were created, so an e-stop never waits behind a stop or a reset
        # that arrived with it (the race bench saw it wait behind two stops).
        self.create_service(Trigger, names.SERVICE_DRIVE_ESTOP, self.on_estop)
        self.create_service(Trigger, names.SERVICE_DRIVE_STOP, self.on_stop)
        self.create_service(Trigger, names.SERVICE_DRIVE_RESET, self.on_reset)
        # Setpoints and references are followed only while the operator's controller arms
        # the drive (couch_interfaces.arming); when its arm ends, the couch brakes to rest.
        self.gate = DriveGate(self, key, self.on_arm_lapse)
        self.create_timer(1.0, self.publish_periodic_report)
        self.report_to_new_subscribers(self.diag_pub, self.publish_diagnostics)
        self.create_timer(REFUSAL_LOG_S, self.report_refusals)

        # The pacing thread must get the GIL back quickly when it wakes: with Python's default
        # 5 ms switch interval another thread in the interpreter could hold it that long.
        sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        # The collector never walks the start-up heap again (its one full collection now,
        # not in the loop); simulated time starts after it.
        freeze_startup_heap()
        self.epoch_ns = self.get_clock().now().nanoseconds
        self.pacer = Pacer(self.step_ns, busy_wait_ns=int(round(p['busy_wait_s'] * 1e9)))
        self.lateness_us = self.pacer.percentiles_us()  # as of the last periodic report
        self.realtime_request = request_from_parameters(p)
        self.realtime: RealtimePolicy | None = None  # set by the stepping thread
        self.collector = CollectorWatch().install()  # its pauses hold the stepping thread
        self.running = True
        self.thread = threading.Thread(target=self.loop, name='couch-plant-1kHz', daemon=True)
        self.thread.start()
        self.get_logger().info(
            f'{self.model} plant at {1e9 / self.step_ns:.0f} Hz, publishing every '
            f'{self.publish_every} steps, parameters {params.source}')

    def on_parameters(self, changed: dict[str, Any]) -> None:
        """A change at run time (checked by declare_parameters): the command age, only
        lowered."""
        if 'max_command_age_s' in changed:
            self.max_age_s = changed['max_command_age_s']
            self.get_logger().info(f'max_command_age_s now {self.max_age_s:g} s')

    # ------------------------------------------------------------ real-time loop

    def sim_stamp_ns(self) -> int:
        """ROS time of the plant's current step: start time + steps × 1 ms."""
        return self.epoch_ns + self.plant.steps * self.step_ns

    def loop(self) -> None:
        """The pacing thread: step, publish, repeat until ``running`` is cleared."""
        self.realtime = make_process_realtime(self.realtime_request)
        for problem in self.realtime.problems:
            self.get_logger().warning(f'stepping thread: {problem}')
        if self.realtime.priority:
            # Under SCHED_FIFO the sleep ends on time (lateness p99 57 µs idle at 250 Hz
            # publishing, bench/bench_plant.py): an active wait would only take the core from
            # every other process (45 % of a core instead of 11 %), as it did the replay's.
            self.pacer.busy_wait_ns = 0
        try:
            while self.running:
                due = self.pacer.wait()
                for _ in range(due):
                    with self.lock:
                        self.plant.step()
                    if self.plant.steps % self.publish_every == 0:
                        self.publish_state()
        except PlantError as err:
            self.get_logger().fatal(f'plant fault, stepping stopped: {err}')
            self.last_refusal = f'plant fault: {err}'
        except Exception:
            # The node is going: destroy_node() gave this thread 2 s to stop and then
            # destroyed the publishers under it (a loaded run's SIGTERM: InvalidHandle), or
            # the context was shut down. Any other failure is one.
            if self.running and self.context.ok():
                raise

    def publish_state(self) -> None:
        """Joint states, table-top pose (and /clock) at the current step."""
        with self.lock:
            stamp_ns = self.sim_stamp_ns()
            sample = JointSample(
                names=self.joint_names,
                position=self.plant.joints[0].copy(),
                velocity=self.plant.joint_velocities[0].copy(),
                effort=self.plant.force[0].copy(),
                stamp_ns=stamp_ns,
            )
            pose = self.current_table_top_pose()
        self.state_pub.publish(joint_state_to_msg(sample))
        self.pose_pub.publish(pose_to_msg(StampedTransform.from_matrix(pose, stamp_ns)))
        if self.clock_pub is not None:
            self.clock_pub.publish(Clock(clock=time_from_ns(stamp_ns)))

    def current_table_top_pose(self) -> np.ndarray:
        """The table-top pose of the measured joints (for the hexapod, its extension).

        Raises:
            PlantFault: the joints have no pose (``loop`` stops stepping).
        """
        return self.plant.table_top_poses()[0]

    # ------------------------------------------------------------ commands

    def refuse(self, what: str, err: Exception) -> None:
        """Count, log and report a refused command; the couch holds.

        The first refusal after a quiet second is logged and published at once; a flood
        (a broken neighbour at 1 kHz) is summed up once a second by ``report_refusals``,
        so that the log and /diagnostics say how many and the last, without a line each.
        """
        self.refused += 1
        self.refused_unreported += 1
        self.last_refusal = f'{what} refused: {err}'
        self.last_refusal_s = time.monotonic()
        if self.last_refusal_s - self.refusal_logged_s >= REFUSAL_LOG_S:
            self.report_refusals()

    def report_refusals(self) -> None:
        """Log the refusals since the last report (if any) and publish /diagnostics."""
        count, self.refused_unreported = self.refused_unreported, 0
        if count == 0:
            return
        self.refusal_logged_s = time.monotonic()
        more = f' ({count} refused since the last report)' if count > 1 else ''
        self.get_logger().warning(f'{self.last_refusal}; the couch holds{more}')
        self.publish_diagnostics()

    def on_arm_lapse(self, reason: str) -> None:
        """The drive's arm ended: brake to rest at the limits and hold."""
        with self.lock:
            self.plant.halt()
        self.get_logger().info(reason)
        self.publish_diagnostics()

    def on_setpoint(self, msg: JointState) -> None:
        """A joint setpoint: validate, check the arm, then make it the reference."""
        try:
            sample = joint_state_from_msg(msg, expected_names=self.joint_names,
                                          now_ns=self.get_clock().now().nanoseconds,
                                          max_age_s=self.max_age_s)
            unarmed = self.gate.refusal(names.TOPIC_SETPOINT)
            if unarmed is not None:
                raise ContractError(unarmed)
            with self.lock:
                self.plant.set_joint_reference(sample.position)
        except (ContractError, PlantError) as err:
            self.refuse('setpoint', err)
            return
        self.accepted += 1

    def on_pose(self, msg: PoseStamped) -> None:
        """A table-top pose reference: validate, convert, make it the reference."""
        try:
            pose = pose_from_msg(msg, now_ns=self.get_clock().now().nanoseconds,
                                 max_age_s=self.max_age_s)
            unarmed = self.gate.refusal(names.TOPIC_REFERENCE_POSE)
            if unarmed is not None:
                raise ContractError(unarmed)
            with self.lock:
                self.plant.set_pose_reference(pose.matrix)
        except (ContractError, PlantError) as err:
            self.refuse('pose reference', err)
            return
        self.accepted += 1

    def on_stop(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """Controlled stop."""
        with self.lock:
            self.plant.stop()
        response.success, response.message = True, f'couch {self.plant.mode.value}'
        self.get_logger().info('stop: decelerating and holding')
        self.publish_diagnostics()  # the new drive state, before the answer
        return response

    def on_estop(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """Emergency stop: brakes now."""
        with self.lock:
            self.plant.estop()
        self.latch.estop(time.monotonic())
        response.success, response.message = True, 'couch estopped: brakes on'
        self.get_logger().warning('e-stop: brakes on')
        self.publish_diagnostics()
        return response

    def on_reset(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """Leave stop or e-stop (nothing to do when running): after a stop the couch goes on
        braking to rest within its limits, after an e-stop it holds where it stands."""
        if self.plant.mode is PlantMode.ESTOPPED:
            released, why = self.latch.reset(time.monotonic())
            if not released:
                response.success, response.message = False, f'reset refused: {why}'
                self.get_logger().warning(response.message)
                return response
        with self.lock:
            previous = self.plant.mode
            if previous is not PlantMode.RUNNING:
                self.plant.reset_mode()
            self.resets = self.resets.taken()
        response.success = True
        response.message = f'couch was {previous.value}, now {self.plant.mode.value}'
        self.publish_diagnostics()  # with the new count, before the answer
        return response

    # ------------------------------------------------------------ diagnostics

    def publish_periodic_report(self) -> None:
        """The report of every second, with the lateness percentiles computed afresh."""
        self.lateness_us = self.pacer.percentiles_us()
        self.publish_diagnostics()

    def publish_diagnostics(self) -> None:
        """Step statistics, mode and the last refusal on /diagnostics.

        The lateness percentiles are those of the last periodic report: computing them over
        the window takes about 3 ms, and a report of a new drive state (a stop, an e-stop,
        published before the service answers) must not wait for that."""
        pacer = self.pacer
        # The steps done and the simulated time, read together: the pacer counts a step
        # when it hands it out, before the plant has taken it, so its count and the plant's
        # time read apart could disagree by the steps in progress.
        with self.lock:
            steps, sim_time_s = self.plant.steps, self.plant.time_s
        elapsed_s = max((time.monotonic_ns() - pacer.start_ns) * 1e-9, 1e-9)
        lateness = self.lateness_us
        mode = self.plant.mode
        # A refusal is news for REFUSAL_NEWS_S; then the level says the mode again (the
        # counts and the last refusal stay in the values).
        refusal_is_news = time.monotonic() - self.last_refusal_s <= REFUSAL_NEWS_S
        level = Level.OK
        if mode is PlantMode.STOPPED or refusal_is_news:
            level = Level.WARN
        if mode is PlantMode.ESTOPPED or not self.thread.is_alive():
            level = Level.ERROR
        status = Status(
            level=level,
            name='couch_plant',
            message=self.last_refusal if refusal_is_news else f'{mode.value}',
            hardware_id=f'simulated_{self.model}',
            values={
                'mode': mode.value,
                names.DRIVE_STATE_KEY: DRIVE_STATES[mode].value,
                names.DRIVE_RESETS_KEY: str(self.resets),
                'last_refusal': self.last_refusal,
                'steps': str(steps),
                'sim_time_s': str(sim_time_s),
                'step_rate_hz': str(steps / elapsed_s),
                'late_steps': str(pacer.late_steps),
                'lateness_p50_us': str(lateness['p50']),
                'lateness_p99_us': str(lateness['p99']),
                'lateness_p999_us': str(lateness['p999']),
                'lateness_max_us': str(lateness['max']),
                'accepted_commands': str(self.accepted),
                'refused_commands': str(self.refused),
                'extension_angle_rad': str(float(self.plant.extension_angle_rad[0])),
                'busy_wait_s': str(pacer.busy_wait_ns * 1e-9),
                'timer_slack': 'tight' if self.realtime and self.realtime.timer_slack_ns >= 0
                               else 'default',
                'realtime': self.realtime.describe() if self.realtime else 'starting',
                'collector': self.collector.describe(),
                'collector_longest_us': str(self.collector.longest_us),
                **self.gate.values(),
            },
        )
        array = DiagnosticArray()
        array.header.stamp = time_from_ns(self.get_clock().now().nanoseconds)
        array.status = [status_to_msg(status)]
        self.diag_pub.publish(array)

    def destroy_node(self) -> None:
        """Stop the pacing thread before the node goes."""
        self.running = False
        if self.thread.is_alive():
            self.thread.join(timeout=2.0)
        self.collector.uninstall()
        super().destroy_node()


def main(args: Sequence[str] | None = None) -> int:
    """Run the plant node."""
    return run_node(PlantNode, args, HELP)


if __name__ == '__main__':
    raise SystemExit(main())
