"""Every node of the suite stops cleanly on SIGINT and on SIGTERM: exit 0, no traceback.

All nodes run at once (one room's worth of processes, so the test stays short), each is
waited for until it is up, then each gets a signal: SIGINT and SIGTERM in turn, so that both
are sent in one run. Every node takes the two through the same handler (``run_node``'s, the
console scripts' ``EntryPoint`` and the mock device's own), and every test of the suite
stops its processes with SIGINT first. A stop is ordinary: no ``FATAL``, no
``Traceback``, no exception (``...Error``) anywhere in a node's output, and nothing logged
as an error or a failure after the signal (such as rosout's "Failed to publish log message"
once the context is gone).
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from couch_interfaces.processes import NodeProcess

#: Anywhere in the output: a crash, not a stop.
NEVER = re.compile(r'FATAL|Traceback|Error')
#: After the stop signal: an error report or a failure caused by stopping.
NOT_ON_STOP = re.compile(r'\[ERROR\]|Failed|failed')
UP_S = 120.0  # generous: nine interpreters import numpy, scipy and numba on two busy cores
STOP_S = 30.0

#: A ROS node is up once run_node has logged its environment.
UP = 'discovery range'


def _wait_or_dump(name: str, process: NodeProcess) -> int:
    """The exit code; a node still running after STOP_S fails the test with every thread's
    stack (SIGUSR1: run_node's faulthandler)."""
    try:
        return process.wait(timeout_s=STOP_S)
    except subprocess.TimeoutExpired:
        os.kill(process.pid, signal.SIGUSR1)
        time.sleep(2.0)
        pytest.fail(f'{name} still running {STOP_S:g} s after the signal:\n{process.output()}')


def _trace_bag(tmp_path: Path) -> Path:
    """A 60 s trace, longer than the test: the replay is mid-play when it is stopped."""
    from couch_sim.bags.trace_to_bag import main as trace_to_bag

    trace = tmp_path / 'trace.csv'
    trace.write_text('time_s,x_mm,y_mm,z_mm\n'
                     + ''.join(f'{0.1 * k:.1f},{k % 7},0,0\n' for k in range(600)))
    assert trace_to_bag([str(trace), '--format', 'csv', str(tmp_path / 'trace')]) == 0
    return tmp_path / 'trace'


def test_every_node_stops_cleanly(suite_process: Callable[..., NodeProcess],
                                  tmp_path: Path) -> None:
    link = tmp_path / 'couch_tty'
    device = suite_process('couch_sim', 'couch_mock_device', '--port-link', str(link))
    assert device.wait_for_line('couch on', timeout_s=UP_S), device.output()
    trace = _trace_bag(tmp_path)
    # name: (process, the line that says it is up)
    nodes = {
        'couch_bridge': (suite_process('couch_bridge', 'couch_bridge', '--ros-args',
                                       '-p', f'port:={link}'), 'link connected'),
        'couch_controller': (suite_process('couch_controller', 'couch_controller'), UP),
        'couch_plant': (suite_process('couch_sim', 'couch_plant'), UP),
        'couch_ideal_plant': (suite_process('couch_sim', 'couch_ideal_plant', '--ros-args',
                                            '-p', 'model:=hexapod'), UP),
        'couch_imaging': (suite_process('couch_sim', 'couch_imaging'), UP),
        'couch_record': (suite_process('couch_sim', 'couch_record', '--ros-args',
                                       '-p', f'output:={tmp_path / "bag"}'), UP),
        # Up once it plays (it waits for the recorder's subscription first).
        'couch_replay': (suite_process('couch_sim', 'couch_replay', '--ros-args',
                                       '-p', f'bag:={trace}', '-p', 'wait_for_subscribers_s:=60.0'),
                         UP),
        # The launcher, with one node of its own (up once that is): it passes the signal on.
        'couch_room': (suite_process('couch_sim', 'couch_room', '--no-imaging',
                                     '--no-controller'), UP),
    }
    for name, (process, line) in nodes.items():
        assert process.wait_for_line(line, timeout_s=UP_S), f'{name} not up:\n{process.output()}'
    assert nodes['couch_record'][0].wait_for_line('recording /patient/tumor_position',
                                                  timeout_s=UP_S), nodes['couch_record'][0].output()
    # The device goes last, so that the bridge does not see its link lost while it stops.
    stopping = [*nodes.items(), ('couch_mock_device', (device, ''))]
    signals = {name: (signal.SIGINT, signal.SIGTERM)[k % 2]
               for k, (name, _) in enumerate(stopping)}
    assert set(signals.values()) == {signal.SIGINT, signal.SIGTERM}
    signalled_at = {}
    for name, (process, _) in stopping[:-1]:
        signalled_at[name] = len(process.lines)
        os.killpg(process.pid, signals[name])
    codes = {name: _wait_or_dump(name, process) for name, (process, _) in stopping[:-1]}
    signalled_at['couch_mock_device'] = len(device.lines)
    os.killpg(device.pid, signals['couch_mock_device'])
    codes['couch_mock_device'] = device.wait(timeout_s=STOP_S)

    problems = {}
    for name, (process, _) in stopping:
        lines = list(process.lines)
        bad = [x for x in lines if NEVER.search(x)]
        bad += [x for x in lines[signalled_at[name]:] if NOT_ON_STOP.search(x)]
        if codes[name] != 0 or bad:
            problems[name] = (codes[name], bad, process.output())
    assert not problems, '\n'.join(
        f'--- {name} ({signals[name].name}): exit {code}, {bad}\n{output}'
        for name, (code, bad, output) in problems.items())


def test_an_executor_cut_short_by_a_stop_is_collected_quietly(domain_id: int) -> None:
    """A stop signal that shuts the context down while the executor is built (seen in CI:
    ``'SingleThreadedExecutor' object has no attribute '_sigint_gc'`` from ``__del__``)."""
    import gc
    import sys

    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from couch_interfaces.node_support import _Executor

    def collected_complaints(executor_class: type) -> list[str]:
        context = rclpy.Context()
        rclpy.init(context=context, domain_id=domain_id)
        context.shutdown()
        complaints: list[str] = []
        previous = sys.unraisablehook
        sys.unraisablehook = lambda u: complaints.append(f'{u.exc_type.__name__}: {u.exc_value}')
        try:
            with pytest.raises(Exception):  # noqa: B017 - rclpy raises its own kinds here
                executor_class(context=context)
            gc.collect()
        finally:
            sys.unraisablehook = previous
        return complaints

    # The failure is real with rclpy's class, so the check can fail...
    assert any('_sigint_gc' in c for c in collected_complaints(SingleThreadedExecutor))
    # ... and the suite's executor is collected without a word.
    assert collected_complaints(_Executor) == []


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=lambda s: s.name)
def test_a_stop_right_as_a_node_comes_up_is_clean(
        sig: signal.Signals, suite_process: Callable[..., NodeProcess]) -> None:
    """A stop signal just after the node's first line lands while rclpy builds the executor
    (seen: ``'SignalHandlerGuardCondition' object has no attribute '_GuardCondition__gc'``,
    and a segmentation fault). The signal waits until the node spins, then stops it."""
    for _ in range(3):
        node = suite_process('couch_sim', 'couch_imaging')
        assert node.wait_for_line(UP, timeout_s=UP_S), node.output()
        os.killpg(node.pid, sig)
        assert node.wait(timeout_s=STOP_S) == 0, node.output()
        assert not NEVER.search(node.output()), node.output()


def _has_loaded(pid: int, library: str) -> bool:
    try:
        return library in Path(f'/proc/{pid}/maps').read_text()
    except OSError:
        return False


@pytest.mark.parametrize(('sig', 'package', 'executable'), [
    (signal.SIGINT, 'couch_controller', 'couch_controller'),
    (signal.SIGTERM, 'couch_sim', 'couch_plant'),
    (signal.SIGINT, 'couch_bridge', 'couch_bridge'),
], ids=lambda v: v.name if isinstance(v, signal.Signals) else v)
def test_a_stop_while_the_executable_still_imports_is_one_line_and_exit_0(
        sig: signal.Signals, package: str, executable: str,
        suite_process: Callable[..., NodeProcess]) -> None:
    """Ctrl-C before the node is up (its imports take seconds on a busy machine): one line,
    exit 0, not a KeyboardInterrupt traceback from inside numba's import."""
    node = suite_process(package, executable)
    deadline = time.monotonic() + UP_S
    # numpy's extension is loaded by the module's imports, after the entry point's handler.
    while not _has_loaded(node.pid, '_multiarray_umath') and time.monotonic() < deadline:
        time.sleep(0.005)
    assert not node.lines, node.output()  # still importing
    os.killpg(node.pid, sig)
    assert node.wait(timeout_s=STOP_S) == 0, node.output()
    assert node.output().strip() == f'{executable}: stopped while starting', node.output()


def test_sigusr1_prints_every_threads_stack_and_the_node_runs_on(
        suite_process: Callable[..., NodeProcess]) -> None:
    """For a node that does not stop or stalls: its stacks, without stopping it."""
    node = suite_process('couch_sim', 'couch_imaging')
    assert node.wait_for_line(UP, timeout_s=UP_S), node.output()
    os.kill(node.pid, signal.SIGUSR1)
    assert node.wait_for_line('most recent call first', timeout_s=10), node.output()
    # Its frames (where it is depends on the moment: building its executor, or the spin).
    assert node.wait_for_line('couch_interfaces/node_support.py', timeout_s=10), node.output()
    assert node.returncode is None
    os.killpg(node.pid, signal.SIGINT)
    assert node.wait(timeout_s=STOP_S) == 0, node.output()
