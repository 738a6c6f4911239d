"""Child processes: output capture, stop escalation, executable lookup."""

from __future__ import annotations

import os
import stat
import sys
from pathlib import Path

import pytest

from couch_interfaces.processes import ExecutableNotFoundError, NodeProcess, find_executable


def test_output_is_recorded_and_exit_code_returned() -> None:
    child = NodeProcess('echo', [sys.executable, '-c', 'print("hello"); raise SystemExit(3)'],
                        echo=None)
    assert child.wait(timeout_s=30) == 3
    assert child.output() == 'hello'
    assert child.wait_for_line('hell', timeout_s=1)


def test_child_gets_the_suite_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv('ROS_AUTOMATIC_DISCOVERY_RANGE', raising=False)
    code = 'import os; print(os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"])'
    child = NodeProcess('env', [sys.executable, '-c', code], echo=None)
    child.wait(timeout_s=30)
    assert child.output() == 'LOCALHOST'


def test_stop_escalates_to_sigkill_for_a_stubborn_child() -> None:
    code = ('import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); '
            'signal.signal(signal.SIGTERM, signal.SIG_IGN); print("ready", flush=True); '
            'time.sleep(60)')
    child = NodeProcess('stubborn', [sys.executable, '-c', code], echo=None)
    assert child.wait_for_line('ready', timeout_s=30)
    assert child.stop(timeout_s=0.5) == -9
    assert child.killed


def test_stop_with_sigint_is_clean() -> None:
    code = 'import time\ntry:\n    print("ready", flush=True); time.sleep(60)\nexcept KeyboardInterrupt:\n    pass'
    child = NodeProcess('polite', [sys.executable, '-c', code], echo=None)
    assert child.wait_for_line('ready', timeout_s=30)
    assert child.stop() == 0
    assert not child.killed


def test_executable_found_in_the_ament_index(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    exe = tmp_path / 'lib' / 'couch_fake' / 'couch_fake_tool_xyz'
    exe.parent.mkdir(parents=True)
    exe.write_text('#!/bin/sh\n')
    exe.chmod(exe.stat().st_mode | stat.S_IXUSR)
    monkeypatch.setenv('AMENT_PREFIX_PATH', os.pathsep.join(['/nonexistent', str(tmp_path)]))
    assert find_executable('couch_fake', 'couch_fake_tool_xyz') == str(exe)


def test_missing_executable_is_reported(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv('AMENT_PREFIX_PATH', '')
    with pytest.raises(ExecutableNotFoundError, match="'couch_nothing' of package 'couch_sim'"):
        find_executable('couch_sim', 'couch_nothing')


def test_processes_are_found_by_their_environment() -> None:
    import subprocess
    import time
    import uuid

    from couch_interfaces.processes import processes_with_environment

    mark = uuid.uuid4().hex
    child = subprocess.Popen(['sleep', '30'], env={'COUCH_TEST_MARK': mark})
    try:
        # Until the child has exec'd, /proc shows the parent's environment.
        deadline = time.monotonic() + 10.0
        while not (found := processes_with_environment('COUCH_TEST_MARK', mark)):
            assert time.monotonic() < deadline
            time.sleep(0.01)
        assert [pid for pid, _ in found] == [child.pid]
        assert 'sleep 30' in found[0][1]
        assert processes_with_environment('COUCH_TEST_MARK', 'nobody') == []
    finally:
        child.kill()
        child.wait()
    assert processes_with_environment('COUCH_TEST_MARK', mark) == []
