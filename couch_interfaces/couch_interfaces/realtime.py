"""Real-time scheduling for the suite's 1 kHz loops: priority, locked memory, CPU affinity.

A loop that must wake every millisecond (the plant's stepping thread, the mock device, the
bridge's serial I/O, the replay's pacing) waits behind every other runnable process of the
machine under Linux's default policy (SCHED_OTHER): with two CPU-bound processes on two
cores it woke milliseconds late. Under SCHED_FIFO the kernel runs it as soon as it is
runnable, ahead of every SCHED_OTHER thread, as ros2_control's controller manager and
``realtime_tools`` run their loops. The kernel's real-time throttling
(``/proc/sys/kernel/sched_rt_runtime_us``, 95 % by default) keeps a share of each core for the
rest of the system even if such a loop never slept.

``make_thread_realtime`` applies a ``RealtimeRequest`` to the calling thread and says what
was granted: without the privilege (CAP_SYS_NICE, or an rtprio limit) the thread keeps
SCHED_OTHER and the refusal is one line of ``RealtimePolicy.problems``, never an exception.
Python's ``os`` module has the scheduler and affinity calls; ``mlockall`` and the timer
slack (``prctl``) are not in the standard library and are called through ctypes, which for
two calls does not warrant a dependency. No clock is read here.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from couch_interfaces.params import ParameterSpec

#: The SCHED_FIFO priority the room gives a 1 kHz loop (ros2_control's controller manager
#: uses 50). The nodes' own default is 0 (off): several real-time processes that together
#: want more than the machine's cores (three test rooms on two cores) starve each other and
#: everything else, which the default policy would have shared out.
LOOP_PRIORITY = 50
#: The SCHED_FIFO priority of an operator's client that holds the enable or arms a drive
#: itself (the room's operator, ``couch_send_correction --hold-enable``,
#: ``couch_send_setpoint``): above the recorder, below the controller (40) and the loops
#: (50). A clinical couch's enable is a switch on the pendant, which no busy computer
#: delays; a client of the default policy was starved by the real-time loops of a loaded
#: machine for longer than the controller's 0.5 s enable timeout (or a drive's 0.1 s arm),
#: and the couch rightly stopped half way.
OPERATOR_PRIORITY = 35
#: SCHED_FIFO priorities Linux allows.
PRIORITY_MIN, PRIORITY_MAX = 1, 99
#: prctl(2) options that set and get the calling thread's timer slack (linux/prctl.h).
_PR_SET_TIMERSLACK, _PR_GET_TIMERSLACK = 29, 30
#: mlockall(2) flags (sys/mman.h): the pages mapped now, and those mapped later.
_MCL_CURRENT, _MCL_FUTURE = 1, 2


@dataclass(frozen=True)
class RealtimeRequest:
    """What a loop asks for.

    Attributes:
        priority: SCHED_FIFO priority 1-99; 0 keeps the default policy (SCHED_OTHER).
        lock_memory: lock the process's pages in RAM (``mlockall``), so that no page fault
            waits for the disk inside the loop.
        cpus: the CPUs the thread may run on; empty for any.
        timer_slack_ns: how late the kernel may end the thread's sleeps to batch wake-ups
            (Linux's default is 50 µs).
    """

    priority: int = LOOP_PRIORITY
    lock_memory: bool = False
    cpus: tuple[int, ...] = ()
    timer_slack_ns: int = 1_000

    def problem(self) -> str | None:
        """Why this request is not valid, or None."""
        if not (self.priority == 0 or PRIORITY_MIN <= self.priority <= PRIORITY_MAX):
            return (f'thread priority must be 0 (off) or {PRIORITY_MIN}..{PRIORITY_MAX} '
                    f'(SCHED_FIFO), got {self.priority}')
        available = os.cpu_count() or 1
        bad = [c for c in self.cpus if not 0 <= c < available]
        if bad:
            return f'CPU affinity {list(self.cpus)}: this machine has CPUs 0..{available - 1}'
        if len(set(self.cpus)) != len(self.cpus):
            return f'CPU affinity {list(self.cpus)} names a CPU twice'
        if self.timer_slack_ns < 1:
            return f'timer slack must be at least 1 ns, got {self.timer_slack_ns}'
        return None


@dataclass(frozen=True)
class RealtimePolicy:
    """What the calling thread got.

    Attributes:
        policy: ``'SCHED_FIFO'`` or ``'SCHED_OTHER'``.
        priority: the SCHED_FIFO priority, 0 under SCHED_OTHER.
        memory_locked: the process's pages are locked.
        cpus: the CPUs the thread may run on.
        timer_slack_ns: the thread's timer slack after the request (a real-time thread has
            none on recent kernels), -1 if it could not be set.
        problems: one line per part of the request that the system refused.
    """

    policy: str
    priority: int
    memory_locked: bool
    cpus: tuple[int, ...]
    timer_slack_ns: int
    problems: tuple[str, ...] = field(default=())

    def describe(self) -> str:
        """One line, as /diagnostics reports it: ``SCHED_FIFO 50, memory locked, CPUs 1``."""
        parts = [f'{self.policy} {self.priority}' if self.priority else self.policy]
        parts.append('memory locked' if self.memory_locked else 'memory not locked')
        parts.append('CPUs ' + ','.join(str(c) for c in self.cpus))
        return ', '.join(parts)


def may_use_fifo() -> bool:
    """Whether this process may set SCHED_FIFO: root (CAP_SYS_NICE) or an rtprio limit."""
    import resource
    return os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_RTPRIO)[0] > 0


def _libc() -> ctypes.CDLL | None:
    try:
        return ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None


def tighten_timer_slack(slack_ns: int = 1_000) -> bool:
    """Ask the kernel to wake the calling thread within ``slack_ns`` of a sleep's end.

    Linux lets a sleeping thread oversleep by its timer slack (50 µs by default) so that it
    can batch wake-ups. Returns False where the call is not available.
    """
    libc = _libc()
    try:
        return libc is not None and bool(libc.prctl(_PR_SET_TIMERSLACK, slack_ns, 0, 0, 0) == 0)
    except AttributeError:
        return False


def _timer_slack_ns() -> int:
    """The calling thread's timer slack, as the kernel applies it (0 for a real-time
    thread on recent kernels: no slack at all); -1 where it cannot be read."""
    libc = _libc()
    try:
        return -1 if libc is None else int(libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0))
    except AttributeError:
        return -1


def _lock_memory() -> str | None:
    libc = _libc()
    if libc is None or not hasattr(libc, 'mlockall'):
        return 'memory not locked: mlockall is not available here'
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
        return f'memory not locked: mlockall: {os.strerror(ctypes.get_errno())}'
    return None


def make_thread_realtime(request: RealtimeRequest) -> RealtimePolicy:
    """Apply ``request`` to the calling thread (the memory lock to the whole process).

    Raises:
        ValueError: an invalid request (see ``RealtimeRequest.problem``).
    """
    why = request.problem()
    if why is not None:
        raise ValueError(why)
    problems: list[str] = []
    # On Linux, pid 0 in these calls is the calling thread, not the whole process.
    tid = threading.get_native_id()
    priority = 0
    if request.priority:
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(request.priority))
            priority = request.priority
        except (OSError, AttributeError) as err:
            problems.append(f'SCHED_FIFO {request.priority} refused ({err}); the loop runs '
                            f'under SCHED_OTHER')
    if request.cpus:
        try:
            os.sched_setaffinity(tid, request.cpus)
        except (OSError, AttributeError) as err:
            problems.append(f'CPU affinity {list(request.cpus)} refused ({err})')
    locked = False
    if request.lock_memory:
        why = _lock_memory()
        locked = why is None
        if why is not None:
            problems.append(why)
    slack = _timer_slack_ns() if tighten_timer_slack(request.timer_slack_ns) else -1
    try:
        cpus = tuple(sorted(os.sched_getaffinity(tid)))
    except (OSError, AttributeError):
        cpus = request.cpus
    return RealtimePolicy('SCHED_FIFO' if priority else 'SCHED_OTHER', priority, locked, cpus,
                          slack, tuple(problems))


def make_process_realtime(request: RealtimeRequest) -> RealtimePolicy:
    """``make_thread_realtime`` for every thread of this process that runs now (the calling
    one's policy is returned; threads started later inherit their creator's).

    A Python loop thread cannot be real-time alone: it needs the interpreter lock, and a
    thread of the same process under the default policy that holds it (the executor in a
    callback) is preempted by every busy process of the machine, and the loop waits with it
    (a priority inversion: a bridge's I/O thread stood still for more than 0.5 s on a
    loaded machine, and its device latched a host-silence fault). So the whole process
    runs at the loop's priority, the middleware's threads that hand it its messages too.

    Raises:
        ValueError: an invalid request.
    """
    policy = make_thread_realtime(request)
    if policy.priority:
        def apply(tid: int) -> None:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(policy.priority))
            if request.cpus:
                os.sched_setaffinity(tid, request.cpus)
        _each_other_thread(apply)
    return policy


def add_operator_priority_argument(parser: Any, why: str) -> None:
    """``--thread-priority`` (default OPERATOR_PRIORITY) on an operator's client's argparse
    ``parser``; ``why`` ends the help: what the priority keeps coming on a busy machine."""
    parser.add_argument('--thread-priority', type=int, default=OPERATOR_PRIORITY,
                        choices=range(0, 100), metavar='0-99',
                        help='run the client under SCHED_FIFO at this priority where the system '
                             f"allows it (default {OPERATOR_PRIORITY}, below the room's "
                             f'controller at 40), so that {why}; 0: the default policy')


def make_operator_realtime(priority: int, prog: str) -> None:
    """An operator's client's process under SCHED_FIFO ``priority`` (0: left as it is);
    each refusal printed to stderr, prefixed by ``prog``."""
    if priority:
        for problem in make_process_realtime(RealtimeRequest(priority=priority)).problems:
            print(f'{prog}: {problem}', file=sys.stderr)


def make_process_ordinary() -> None:
    """Every thread of this process back to the default policy (SCHED_OTHER), the undoing of
    ``make_process_realtime``; a refusal is skipped."""
    def apply(tid: int) -> None:
        os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
    with contextlib.suppress(OSError):
        apply(threading.get_native_id())
    _each_other_thread(apply)


def set_process_nice(value: int) -> int:
    """Give every thread of this process the nice value ``value`` (on Linux each thread has
    its own; threads started later inherit their creator's), for work that needs its share
    of the cores rather than deadlines; returns the value in effect (the old one where the
    system refused: below 0 needs the privilege)."""
    def apply(tid: int) -> None:
        os.setpriority(os.PRIO_PROCESS, tid, value)
    me = threading.get_native_id()
    with contextlib.suppress(OSError):
        apply(me)
    _each_other_thread(apply)
    return os.getpriority(os.PRIO_PROCESS, me)


def _each_other_thread(apply: Callable[[int], None]) -> None:
    """``apply`` to every thread of this process but the calling one; a thread that ended
    meanwhile, or a refusal, is skipped."""
    me = threading.get_native_id()
    for entry in os.listdir('/proc/self/task'):
        tid = int(entry)
        if tid != me:
            with contextlib.suppress(OSError):
                apply(tid)


def realtime_parameters(loop: str, priority: int = 0) -> tuple[ParameterSpec, ...]:
    """The ROS parameters of a node with a real-time loop (``loop`` names it in the help):
    ``thread_priority`` (default ``priority``), ``lock_memory`` and ``cpu``, read at start."""
    return (
        ParameterSpec('thread_priority', priority,
                      f'SCHED_FIFO priority of the {loop} (0: the default policy); refused '
                      f'without the privilege, with one warning', minimum=0,
                      maximum=PRIORITY_MAX),
        ParameterSpec('lock_memory', False, 'lock the process\'s memory in RAM (mlockall)'),
        ParameterSpec('cpu', -1, f'the CPU the {loop} runs on (-1: any)', minimum=-1,
                      maximum=(os.cpu_count() or 1) - 1),
    )


def request_from_parameters(values: Mapping[str, Any]) -> RealtimeRequest:
    """The request that ``realtime_parameters``' values make."""
    cpu = int(values['cpu'])
    return RealtimeRequest(priority=int(values['thread_priority']),
                           lock_memory=bool(values['lock_memory']),
                           cpus=() if cpu < 0 else (cpu,))
