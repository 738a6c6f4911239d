"""The treatment-room scenario of ``couch_demo`` (the README's main command).

1. ``couch_room`` starts the room: the Protura-type hexapod behind the serial bridge and the
   mock device (or the plant node with ``--hardware plant``), the controller, the imaging
   node and the recorder (MCAP, every topic of the suite).
2. This process is the operator: it holds the hold-to-run enable (letting go of it and
   pressing it again after each correction: one correction per press), and shows progress.
3. The imaging node finds the patient's setup error, asks for the correction, verifies it
   and corrects again while it is outside tolerance.
4. Once verified, a real liver trace (shipped in ``couch_sim/room/traces``) is replayed as the
   tumour position with tracking on, for ``--trace-s`` seconds (60 by default).
5. The room shuts down, ``couch_bag_report`` summarizes the bag, and the result is printed:
   setup residual, tracking e_RMS with and without tracking and the reduction, and where the
   bag and the plots are.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import tempfile
import time
from pathlib import Path

import yaml

from couch_controller.motion import ENABLE_LAPSED
from couch_interfaces import names, qos
from couch_interfaces.processes import NodeProcess, find_executable
from couch_interfaces.realtime import (
    OPERATOR_PRIORITY,
    RealtimeRequest,
    make_process_ordinary,
    make_process_realtime,
)
from couch_interfaces.statuses import OUTCOMES, CorrectionResult, StatusKey, StatusName
from couch_sim.bags.traces import Trace
from couch_sim.room.launcher import DEFAULT_PARAMS, Room, replay_spec, room_nodes

#: How long the operator lets go of the enable between two corrections, s.
RELEASE_S = 0.3
TRACE = Path(__file__).resolve().parent / 'traces' / 'LiverTraj_RegularBreathing70s_robot.txt'


def offline_reduction(trace: Trace, model: str) -> float:
    """The reduction the offline evaluator gives for ``trace`` with the room's controller
    settings (its tracked directions and predictor): the live figure's counterpart."""
    from couch_sim.evaluation.evaluate import evaluate
    from couch_sim.plant.parameters import default_parameters

    room = yaml.safe_load(DEFAULT_PARAMS.read_text())['couch_controller']['ros__parameters']
    return evaluate(trace, default_parameters(model), directions=tuple(room['directions']),
                    predictor=room['predictor']).reduction


def say(text: str) -> None:
    print(f'couch_demo: {text}', flush=True)


def run_room_demo(model: str, hardware: str, out_dir: Path, trace_s: float,
                  setup_timeout_s: float, echo: bool) -> int:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from std_srvs.srv import SetBool

    from couch_interfaces.conversions import status_from_msg
    from couch_interfaces.node_support import CouchNode, init_ros, spin_until
    from couch_sim.bags.trace_to_bag import write_trace_bag
    from couch_sim.bags.traces import load_trace

    started = time.monotonic()
    bag = out_dir / 'bag'
    if bag.exists():
        say(f'{bag} exists: give a new --out folder')
        return 2
    out_dir.mkdir(parents=True, exist_ok=True)
    trace_bag = Path(tempfile.mkdtemp(prefix='couch-demo-')) / 'trace'
    trace = load_trace(TRACE, 'kim').head(trace_s)
    write_trace_bag(trace, trace_bag, time.time_ns())
    work = Path(tempfile.mkdtemp(prefix='couch-room-'))
    # The demo's result is read from its bag: a recording that fails ends the demo.
    specs = room_nodes(model, hardware, DEFAULT_PARAMS, work, str(bag), None, True, True,
                       stop_on_recorder_failure=True)
    room = Room(specs, DEFAULT_PARAMS, echo=echo)
    init_ros()
    node = CouchNode('couch_demo_operator')
    imaging: dict[str, str] = {}
    controller: dict[str, str] = {}

    def on_diag(msg: DiagnosticArray) -> None:
        for raw in msg.status:
            s = status_from_msg(raw)
            if s.name == StatusName.IMAGING:
                imaging.update(s.values)
            elif s.name == StatusName.MOTION:
                controller.update(s.values)

    node.create_subscription(DiagnosticArray, names.TOPIC_DIAGNOSTICS, on_diag, qos.STATE)
    enable = node.create_client(SetBool, names.SERVICE_ENABLE)
    last_press = [0.0]
    # The controller executes one correction per press of the enable, as the motion-enable
    # and move buttons of a clinical couch: after each correction the operator lets go of
    # the enable and presses it again for the next (RELEASE_S later).
    release_until = [-math.inf]
    # The refreshes sent since the last release, not answered yet. A hold not refreshed
    # within the controller's timeout (this process held up, as on a busy machine) has
    # lapsed, and a lapse is no release: the controller refuses every true until a false.
    # The operator then does what it says: lets go of the enable and presses it again.
    refreshes: list = []

    def on_correction(msg: DiagnosticStatus) -> None:
        values = status_from_msg(msg).values
        # A request refused for the couch's state (retry: true, e.g. no couch state yet) is
        # asked again by the imaging node once the enable is pressed anew: without the
        # release, the room waited for that press until the setup timed out.
        result = values.get(StatusKey.RESULT)
        if result in OUTCOMES or (
                result == CorrectionResult.REJECTED and values.get(StatusKey.RETRY) == 'true'):
            release_until[0] = time.monotonic() + RELEASE_S
            refreshes.clear()
            if enable.service_is_ready():
                enable.call_async(SetBool.Request(data=False))

    node.create_subscription(DiagnosticStatus, names.TOPIC_CORRECTION_STATUS, on_correction,
                             qos.LATCHED_STATUS)

    def hold_enable() -> None:
        now = time.monotonic()
        for future in [f for f in refreshes if f.done()]:
            refreshes.remove(future)
            answer = future.result()
            if (answer is not None and not answer.success
                    and answer.message.startswith(ENABLE_LAPSED) and now >= release_until[0]):
                say(f'operator: {answer.message}')
                refreshes.clear()  # answers to trues sent before this release
                release_until[0] = now + RELEASE_S
                enable.call_async(SetBool.Request(data=False))
                return
        if enable.service_is_ready() and now >= release_until[0] and now - last_press[0] > 0.15:
            refreshes.append(enable.call_async(SetBool.Request(data=True)))
            last_press[0] = now

    def spin(seconds: float, until=lambda: False) -> bool:  # noqa: ANN001
        """Spin holding the enable; True once ``until()`` holds, False on timeout or when a
        node of the room died."""
        spin_until(node, lambda: room.dead() is not None or until(), seconds, period_s=0.02,
                   each=hold_enable)
        return room.dead() is None and until()

    code = 1
    faults: list[str] = []
    try:
        say(f'starting the room ({model}, {"serial bridge + mock device" if hardware == "bridge" else "plant node"})')
        room.start()
        # After the room started (its processes do not inherit it), before holding the enable.
        hand = make_process_realtime(RealtimeRequest(priority=OPERATOR_PRIORITY))
        for problem in hand.problems:
            say(f'operator: {problem}')
        say('room up; holding the enable; imaging the patient')
        attempt_seen = '0'

        def setup_done() -> bool:
            nonlocal attempt_seen
            if imaging.get('attempt', '0') != attempt_seen:
                attempt_seen = imaging.get('attempt', '0')
                if 'setup_error_mm' in imaging and attempt_seen == '1':
                    say(f'setup error found: {imaging["setup_error_mm"]} mm, '
                        f'{imaging["setup_error_deg"]} deg; correcting')
                elif attempt_seen != '1':
                    say(f'verification outside tolerance ({imaging.get("residual_mm")} mm, '
                        f'{imaging.get("residual_deg")} deg): correction {attempt_seen}')
            return imaging.get('state') in ('verified', 'failed')

        if not spin(setup_timeout_s, setup_done):
            died = room.dead()
            say(f'setup did not finish: {f"{died[0]} died" if died else "timeout"}')
            for name, process in room.processes.items():
                print(f'--- {name}\n' + '\n'.join(list(process.lines)[-15:]), file=sys.stderr)
            return 1
        if imaging['state'] != 'verified':
            say(f'setup failed after {imaging["attempt"]} corrections')
            return 1
        say(f'setup verified after {imaging["attempt"]} correction(s): residual '
            f'{float(imaging["residual_mm"]):.3f} mm, {float(imaging["residual_deg"]):.3f} deg')
        say(f'replaying {TRACE.name} ({trace.duration_s:.0f} s) with tracking on')
        room.add(replay_spec(str(trace_bag), recording=True))
        t0 = time.monotonic()
        next_note = 10.0
        while room.processes['couch_replay'].returncode is None:
            spin(0.5)
            died = room.dead()
            if died is not None:
                say(f'{died[0]} ended with code {died[1]} during tracking:\n'
                    + '\n'.join(list(room.processes[died[0]].lines)[-15:]))
                return 1
            if time.monotonic() - t0 >= next_note:
                state = controller.get('state', '?')
                if state in ('fault', 'estop') and not faults:
                    faults.append(controller.get('reason', state))
                why = f' ({controller.get("reason")})' if state in ('fault', 'estop', 'stopped') else ''
                say(f'tracking: {next_note:.0f} s of {trace.duration_s:.0f} s, couch '
                    f'{state}{why}, lag estimate {controller.get("tracking_lag_s", "?")} s')
                next_note += 10.0
        spin(1.0)
        if controller.get('state') in ('fault', 'estop') and not faults:
            faults.append(controller.get('reason', controller['state']))
        say('trace done; shutting the room down')
        code = 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        room.stop()
        # The report and the offline figure are ordinary work again: not above others (every
        # thread, as every thread was raised: numpy's BLAS threads do the report's work).
        make_process_ordinary()
        for scratch in (trace_bag.parent, work):  # the trace bag and the pty's folder
            shutil.rmtree(scratch, ignore_errors=True)
    report_dir = out_dir / 'report'
    report = NodeProcess('couch_bag_report', [find_executable('couch_sim', 'couch_bag_report'),
                                              str(bag), '--out', str(report_dir)], echo=None)
    if report.wait(timeout_s=120) != 0:
        say('the bag report failed:\n' + report.output())
        return 1
    summary = json.loads((report_dir / 'summary.json').read_text())
    tracking = summary.get('tracking', {})
    results = {
        'setup_residual_mm': float(imaging['residual_mm']),
        'setup_residual_deg': float(imaging['residual_deg']),
        'setup_true_residual_mm': float(imaging['true_residual_mm']),
        'setup_true_residual_deg': float(imaging['true_residual_deg']),
        'corrections': int(imaging['attempt']),
        'e_rms_static_mm': tracking.get('e_rms_static_mm', float('nan')),
        'e_rms_tracking_mm': tracking.get('e_rms_tracking_mm', float('nan')),
        'reduction': tracking.get('reduction', float('nan')),
        'offline_reduction': offline_reduction(trace, model),
        'bag': str(bag), 'plots': [str(report_dir / p) for p in summary.get('plots', [])],
        'wall_s': time.monotonic() - started,
    }
    (out_dir / 'result.json').write_text(json.dumps(results, indent=2))
    print('', flush=True)
    say('result')
    print(f'  setup residual (verification image): {results["setup_residual_mm"]:.3f} mm, '
          f'{results["setup_residual_deg"]:.3f} deg after {results["corrections"]} correction(s) '
          f'(true: {results["setup_true_residual_mm"]:.3f} mm, {results["setup_true_residual_deg"]:.3f} deg)')
    print(f'  tracking e_RMS: {results["e_rms_static_mm"]:.2f} mm without tracking, '
          f'{results["e_rms_tracking_mm"]:.2f} mm with it: reduction {100 * results["reduction"]:.1f} %')
    print(f'  the same trace offline (couch_track\'s loop, the room\'s controller settings): '
          f'reduction {100 * results["offline_reduction"]:.1f} %')
    print(f'  bag: {bag}')
    print(f'  report and plots: {report_dir}')
    print(f'  ({results["wall_s"]:.0f} s)', flush=True)
    if faults:
        say(f'the couch faulted during tracking: {faults[0]}')
        return 1
    return code
