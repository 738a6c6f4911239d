"""Test isolation for the whole suite: ROS domain, log folder, discovery range, processes.

- Each pytest process (the run, or each xdist worker) takes a ``ROS_DOMAIN_ID`` in 1–100
  that no other running test process on this machine holds (a lock file per id), so
  concurrent runs never see each other's nodes.
- ``ROS_LOG_DIR`` points into a temporary folder, removed at the end;
  ``ROS_AUTOMATIC_DISCOVERY_RANGE`` is ``LOCALHOST`` unless the user set it.
- ``suite_process`` starts executables of the suite and stops them after the test; every
  test fails if it leaves a child process running.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

# Import the real packages before collection: pytest's importlib mode names a test module
# after its path (couch_kinematics.test.test_poses) and puts an empty placeholder module
# for each missing parent into sys.modules, which would shadow the installed package.
import couch_bridge  # noqa: F401
import couch_controller  # noqa: F401
import couch_kinematics  # noqa: F401
import couch_sim  # noqa: F401
from couch_interfaces.arming import create_key
from couch_interfaces.domains import DomainClaim, claim_domain_id
from couch_interfaces.drive_arm import ROOM_KEY_VAR
from couch_interfaces.environment import suite_environment
from couch_interfaces.processes import NodeProcess, find_executable

#: This process's claim on its ROS domain id, held until the process exits.
_claim: DomainClaim | None = None


def pytest_configure(config: pytest.Config) -> None:
    """Set the isolated ROS environment before any test imports rclpy."""
    global _claim
    _claim = claim_domain_id()
    os.environ['ROS_DOMAIN_ID'] = str(_claim.domain_id)
    log_dir = tempfile.mkdtemp(prefix='couch-test-ros-log-')
    os.environ['ROS_LOG_DIR'] = log_dir
    # A room key of this test process's own (mode 0600), which every node it starts reads:
    # the drives follow only commands their controller arms under it (couch_interfaces.arming).
    os.environ[ROOM_KEY_VAR] = os.path.join(log_dir, 'room_key')
    create_key(os.environ[ROOM_KEY_VAR])
    os.environ.update(suite_environment())


def pytest_unconfigure(config: pytest.Config) -> None:
    """Remove this process's ROS log folder (what a test needs from a log, it reads from the
    process's output)."""
    log_dir = os.environ.get('ROS_LOG_DIR', '')
    if os.path.basename(log_dir).startswith('couch-test-ros-log-'):
        shutil.rmtree(log_dir, ignore_errors=True)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Long tests first (stable otherwise): the workers then finish at about the same time,
    instead of one running a long test alone at the end."""
    items.sort(key=lambda item: item.get_closest_marker('long') is None)


def _live_children() -> set[int]:
    """Pids of this process's children that are still running (not zombies)."""
    me = os.getpid()
    children = set()
    for entry in Path('/proc').iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / 'stat').read_text()
        except OSError:
            continue
        # Fields after the parenthesised command: state, ppid, ...
        state, ppid = stat.rsplit(')', 1)[1].split()[:2]
        if int(ppid) == me and state != 'Z':
            children.add(int(entry.name))
    return children


@pytest.fixture(autouse=True)
def _no_leaked_processes() -> Iterator[None]:
    before = _live_children()
    yield
    leaked = _live_children() - before
    assert not leaked, f'test left child processes running: {sorted(leaked)}'


@pytest.fixture
def domain_id() -> int:
    """This test process's ROS domain id."""
    return int(os.environ['ROS_DOMAIN_ID'])


@pytest.fixture
def suite_process() -> Iterator[Callable[..., NodeProcess]]:
    """Factory: ``suite_process(package, executable, *args, env=None)`` starts a child.

    Everything started is stopped after the test (SIGINT, then SIGTERM, then SIGKILL
    followed by a clean-up of the shared-memory segments it left).
    """
    started: list[NodeProcess] = []

    def start(
        package: str, executable: str, *args: str, env: dict[str, str] | None = None
    ) -> NodeProcess:
        process = NodeProcess(
            executable,
            [find_executable(package, executable), *args],
            env=env,
            echo=None,
        )
        started.append(process)
        return process

    yield start
    for process in reversed(started):
        process.stop()


@pytest.fixture
def ros_node() -> Iterator[object]:
    """An rclpy node in this test process, on the test domain, in its own context."""
    import rclpy

    from couch_interfaces.node_support import CouchNode

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=int(os.environ['ROS_DOMAIN_ID']))
    node = CouchNode('couch_test_probe', context=context)
    try:
        yield node
    finally:
        node.destroy_node()
        context.try_shutdown()


def _spin_until(node: Any, condition: Callable[[], bool], timeout_s: float) -> bool:
    """Spin ``node`` until ``condition()`` holds; False after ``timeout_s``."""
    import time

    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    try:
        deadline = time.monotonic() + timeout_s
        while not condition():
            if time.monotonic() > deadline:
                return False
            executor.spin_once(timeout_sec=0.05)
        return True
    finally:
        executor.remove_node(node)
        executor.shutdown()


@pytest.fixture
def spin_until() -> Callable[[object, Callable[[], bool], float], bool]:
    """``spin_until(node, condition, timeout_s)``: spin until the condition holds."""
    return _spin_until


@pytest.fixture
def arm_drives(spin_until: Callable[[object, Callable[[], bool], float], bool]
               ) -> Callable[..., object]:
    """``arm_drives(node, *publishers)``: ``node`` arms the suite's drives under the test
    process's room key for the rest of the test (50 Hz, as a controller whose enable is
    held), naming ``publishers`` as the ones whose commands they may follow; it returns
    once a drive subscribes to the arms, and a few have gone."""
    from couch_interfaces import names
    from couch_interfaces.drive_arm import ArmStream, read_room_key

    def arm(node: Any, *publishers: Any) -> ArmStream:
        stream = ArmStream(node, read_room_key(), list(publishers))
        # Each arm a press of its own: this process runs at the default policy, and on a
        # loaded machine it went without the processor for longer than an arm lasts; the
        # drive then takes no arm of that press again (as it must for a controller).
        node.create_timer(0.02, lambda: stream.arm(names.DRIVE_NODES, press=stream.sent + 1))
        assert spin_until(node, lambda: stream.publisher.get_subscription_count() > 0, 30)
        sent = stream.sent
        assert spin_until(node, lambda: stream.sent >= sent + 5, 10)
        return stream
    return arm
