"""Real-time scheduling of a loop's thread: granted where permitted, one line where not."""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
import sys
import threading

import pytest

from couch_interfaces.realtime import (
    RealtimePolicy,
    RealtimeRequest,
    make_thread_realtime,
    may_use_fifo,
    tighten_timer_slack,
)

_PR_GET_TIMERSLACK = 30  # linux/prctl.h


def _in_a_thread(request: RealtimeRequest) -> tuple[RealtimePolicy, int, int, int]:
    """Apply ``request`` in a new thread; return its policy, the scheduler, priority and
    timer slack the kernel reports for that thread."""
    seen: list[tuple[RealtimePolicy, int, int, int]] = []
    libc = ctypes.CDLL(None)

    def loop() -> None:
        policy = make_thread_realtime(request)
        seen.append((policy, os.sched_getscheduler(0), os.sched_getparam(0).sched_priority,
                     libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)))

    thread = threading.Thread(target=loop)
    thread.start()
    thread.join()
    return seen[0]


@pytest.mark.skipif(not may_use_fifo(), reason='this process may not use SCHED_FIFO')
def test_a_loop_thread_gets_sched_fifo_and_the_rest_of_the_process_does_not() -> None:
    policy, scheduler, priority, slack = _in_a_thread(RealtimeRequest(priority=42))
    assert (policy.policy, policy.priority, policy.problems) == ('SCHED_FIFO', 42, ())
    assert (scheduler, priority) == (os.SCHED_FIFO, 42)
    # A real-time thread has no timer slack on recent kernels, at most the one asked for.
    assert 0 <= slack == policy.timer_slack_ns <= 1_000
    assert policy.describe().startswith('SCHED_FIFO 42, memory not locked, CPUs ')
    # The thread that asked, not the process: this one keeps the default policy.
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


def test_priority_zero_keeps_the_default_policy() -> None:
    policy, scheduler, priority, slack = _in_a_thread(RealtimeRequest(priority=0))
    assert (policy.policy, policy.priority, policy.problems) == ('SCHED_OTHER', 0, ())
    assert slack == policy.timer_slack_ns == 1_000
    assert (scheduler, priority) == (os.SCHED_OTHER, 0)
    assert policy.describe().startswith('SCHED_OTHER, memory not locked')


def test_cpu_affinity_is_set_for_the_thread() -> None:
    last = (os.cpu_count() or 1) - 1
    policy, _, _, _ = _in_a_thread(RealtimeRequest(priority=0, cpus=(last,)))
    assert policy.cpus == (last,)
    assert policy.describe().endswith(f'CPUs {last}')
    assert len(os.sched_getaffinity(0)) == (os.cpu_count() or 1)  # this thread untouched


def test_without_the_privilege_the_refusal_is_one_line_and_the_loop_runs() -> None:
    """Without CAP_SYS_NICE and CAP_IPC_LOCK (dropped by setpriv) and with no rtprio or
    memlock limit, SCHED_FIFO and the memory lock are refused: the policy says so in one
    line each, and nothing raises."""
    setpriv = shutil.which('setpriv')
    if os.geteuid() != 0 or setpriv is None:
        pytest.skip('needs root and setpriv (util-linux) to drop the capabilities')
    code = (
        'import resource\n'
        'resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))\n'
        'resource.setrlimit(resource.RLIMIT_MEMLOCK, (0, 0))\n'
        'from couch_interfaces.realtime import RealtimeRequest, make_thread_realtime\n'
        'p = make_thread_realtime(RealtimeRequest(priority=50, lock_memory=True))\n'
        'print(p.policy, p.priority, p.memory_locked)\n'
        'for line in p.problems: print(line)\n'
    )
    drop = '-sys_nice,-ipc_lock'
    out = subprocess.run([setpriv, '--bounding-set', drop, '--inh-caps', drop,
                          sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=60, check=True).stdout.splitlines()
    assert out[0] == 'SCHED_OTHER 0 False'
    assert out[1].startswith('SCHED_FIFO 50 refused (') and 'runs under SCHED_OTHER' in out[1]
    assert out[2].startswith('memory not locked: mlockall: ')
    assert len(out) == 3


@pytest.mark.parametrize(('request_', 'why'), [
    (RealtimeRequest(priority=-1), 'thread priority must be 0 (off) or 1..99'),
    (RealtimeRequest(priority=100), 'thread priority must be 0 (off) or 1..99'),
    (RealtimeRequest(cpus=(4096,)), 'CPU affinity [4096]: this machine has CPUs 0..'),
    (RealtimeRequest(cpus=(-1,)), 'CPU affinity [-1]: this machine has CPUs 0..'),
    (RealtimeRequest(cpus=(0, 0)), 'names a CPU twice'),
    (RealtimeRequest(timer_slack_ns=0), 'timer slack must be at least 1 ns'),
])
def test_an_invalid_request_is_refused_before_anything_changes(
        request_: RealtimeRequest, why: str) -> None:
    assert why in (request_.problem() or '')
    with pytest.raises(ValueError, match='thread priority|CPU affinity|timer slack'):
        make_thread_realtime(request_)
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


def test_the_timer_slack_is_tightened_for_the_calling_thread_only() -> None:
    libc = ctypes.CDLL(None)
    before = libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
    seen: list[tuple[bool, int]] = []

    def stepping_thread() -> None:
        seen.append((tighten_timer_slack(), libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)))

    thread = threading.Thread(target=stepping_thread)
    thread.start()
    thread.join()
    assert seen == [(True, 1_000)]
    assert libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0) == before


def test_set_process_nice_reaches_every_thread_and_says_what_holds() -> None:
    import os
    import threading

    from couch_interfaces.realtime import set_process_nice

    before = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    stop = threading.Event()
    worker = threading.Thread(target=stop.wait)
    worker.start()
    try:
        wanted = min(before + 1, 19)  # raising the value is always allowed
        assert set_process_nice(wanted) == wanted
        assert os.getpriority(os.PRIO_PROCESS, worker.native_id) == wanted
    finally:
        stop.set()
        worker.join()
        set_process_nice(before)  # back (allowed here: the suite runs as root)



def test_make_process_ordinary_undoes_make_process_realtime_on_every_thread() -> None:
    import os
    import threading

    from couch_interfaces.realtime import (
        RealtimeRequest,
        make_process_ordinary,
        make_process_realtime,
        may_use_fifo,
    )

    if not may_use_fifo():
        pytest.skip('SCHED_FIFO not allowed here')
    stop = threading.Event()
    worker = threading.Thread(target=stop.wait)
    worker.start()
    try:
        make_process_realtime(RealtimeRequest(priority=5))
        assert os.sched_getscheduler(worker.native_id) == os.SCHED_FIFO
        make_process_ordinary()
        assert os.sched_getscheduler(worker.native_id) == os.SCHED_OTHER
    finally:
        make_process_ordinary()
        stop.set()
        worker.join()
    assert os.sched_getscheduler(threading.get_native_id()) == os.SCHED_OTHER
