"""Starting and stopping the suite's executables as child processes.

Plain Python (no rclpy). There is no ``ros2 run`` or ``ros2 launch`` in the PyPI wheels, so
the demo, the launcher and the tests start nodes with this. Every child gets
``suite_environment()``, its own session (a terminal's Ctrl-C reaches only the parent,
which then stops the children in order), and its merged stdout/stderr prefixed with its
name and kept for inspection.
"""

from __future__ import annotations

import collections
import os
import shutil
import signal
import subprocess
import sys
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Protocol

from couch_interfaces.environment import suite_environment
from couch_interfaces.errors import ExecutableNotFoundError as ExecutableNotFoundError  # re-exported


class TextSink(Protocol):
    """Where a process's output lines are echoed: a text stream, or anything that writes."""

    def write(self, text: str, /) -> object: ...

    def flush(self) -> object: ...


def find_executable(package: str, executable: str) -> str:
    """Return the path of ``executable`` of ``package``.

    Looks beside the running interpreter (a venv's ``bin``), then on ``PATH``, then in
    ``<prefix>/lib/<package>/`` for each prefix of ``AMENT_PREFIX_PATH`` (a colcon install).
    """
    beside = Path(sys.executable).parent / executable
    if beside.is_file() and os.access(beside, os.X_OK):
        return str(beside)
    on_path = shutil.which(executable)
    if on_path:
        return on_path
    for prefix in filter(None, os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep)):
        candidate = Path(prefix) / 'lib' / package / executable
        if candidate.is_file() and os.access(candidate, os.X_OK):
            return str(candidate)
    msg = (
        f'executable {executable!r} of package {package!r} not found beside '
        f'{sys.executable}, on PATH, or in AMENT_PREFIX_PATH'
    )
    raise ExecutableNotFoundError(msg)


def processes_with_environment(name: str, value: str) -> list[tuple[int, str]]:
    """(pid, command line) of the live processes, other than this one, whose environment
    has ``name=value``.

    Tests give every process they start a unique ``ROS_LOG_DIR``: this finds the ones that
    went out of reach (grandchildren, a shell's jobs in process groups of their own).
    """
    mark = f'{name}={value}'.encode()
    found = []
    for entry in Path('/proc').iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            if mark not in (entry / 'environ').read_bytes().split(b'\0'):
                continue
            state = (entry / 'stat').read_text().rsplit(')', 1)[1].split()[0]
            cmdline = (entry / 'cmdline').read_bytes().replace(b'\0', b' ').decode()
        except OSError:
            continue
        if state != 'Z':
            found.append((int(entry.name), cmdline))
    return found


def clean_shared_memory() -> None:
    """Remove Fast DDS shared-memory segments left by killed processes (zombies only)."""
    fastdds = shutil.which('fastdds', path=str(Path(sys.executable).parent)) or shutil.which(
        'fastdds'
    )
    if fastdds is None:
        return
    # fastdds is a shell wrapper that runs `python3` from PATH: make it the venv's.
    env = dict(os.environ)
    env['PATH'] = str(Path(sys.executable).parent) + os.pathsep + env.get('PATH', '')
    subprocess.run(
        [fastdds, 'shm', 'clean'],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        timeout=30,
        check=False,
    )


def _default_sigint() -> None:
    """In the child before exec: SIGINT back to its default action.

    A parent started in the background by a non-interactive shell (``make test &``, nohup)
    ignores SIGINT, children inherit that, and Python then installs no KeyboardInterrupt
    handler: the polite first stop signal would be lost.
    """
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class NodeProcess:
    """One child process of the suite, with prefixed and recorded output.

    Args:
        name: the prefix of its output lines.
        argv: the command line.
        env: the environment; ``None`` means ``suite_environment()``.
        echo: where to write prefixed output lines, or ``None`` to only record them.
        keep_lines: how many of the last output lines to keep in ``lines``.
    """

    def __init__(
        self,
        name: str,
        argv: Sequence[str],
        *,
        env: Mapping[str, str] | None = None,
        echo: TextSink | None = sys.stdout,
        keep_lines: int = 10_000,
    ) -> None:
        self.name = name
        self.argv = list(argv)
        self.lines: collections.deque[str] = collections.deque(maxlen=keep_lines)
        self.killed = False
        self._echo = echo
        self._new_line = threading.Condition()
        self._popen = subprocess.Popen(
            self.argv,
            env=dict(suite_environment() if env is None else env),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
            start_new_session=True,
            preexec_fn=_default_sigint,
        )
        self._reader = threading.Thread(target=self._read, name=f'{name}-output', daemon=True)
        self._reader.start()

    @property
    def pid(self) -> int:
        """The child's process id."""
        return self._popen.pid

    @property
    def returncode(self) -> int | None:
        """The exit code, or ``None`` while it runs."""
        return self._popen.poll()

    def _read(self) -> None:
        assert self._popen.stdout is not None
        for raw in self._popen.stdout:
            line = raw.rstrip('\n')
            with self._new_line:
                self.lines.append(line)
                self._new_line.notify_all()
            if self._echo is not None:
                self._echo.write(f'[{self.name}] {line}\n')
                self._echo.flush()
        with self._new_line:
            self._new_line.notify_all()

    def output(self) -> str:
        """All kept output lines, joined."""
        with self._new_line:
            return '\n'.join(self.lines)

    def wait_for_line(self, text: str, timeout_s: float) -> bool:
        """Wait until an output line contains ``text``; False after ``timeout_s`` or exit."""
        with self._new_line:
            return self._new_line.wait_for(
                lambda: any(text in line for line in self.lines)
                or not self._reader.is_alive(),
                timeout=timeout_s,
            ) and any(text in line for line in self.lines)

    def wait(self, timeout_s: float | None = None) -> int:
        """Wait for the child to exit and for its output to be read; return its exit code."""
        code = self._popen.wait(timeout=timeout_s)
        self._reader.join(timeout=5.0)
        return code

    def stop(self, timeout_s: float = 5.0, polite: bool = True) -> int:
        """Stop the child: SIGINT, then SIGTERM, then SIGKILL, each after ``timeout_s``.

        With ``polite=False`` it starts with SIGTERM: every executable of the suite stops on
        it as cleanly as on SIGINT (one still importing its modules with one line,
        ``couch_interfaces.entry``); a program that is not one of the suite's may not.

        After a SIGKILL the Fast DDS shared-memory segments it left are removed.

        Returns:
            The child's exit code.
        """
        for sig in (signal.SIGINT, signal.SIGTERM) if polite else (signal.SIGTERM,):
            if self._popen.poll() is not None:
                break
            self._signal(sig)
            try:
                return self.wait(timeout_s)
            except subprocess.TimeoutExpired:
                continue
        if self._popen.poll() is None:
            self._signal(signal.SIGKILL)
            self.killed = True
            self.wait()
            clean_shared_memory()
        return self.wait()

    def _signal(self, sig: signal.Signals) -> None:
        # The child leads its own session: signal its whole group, so that anything it
        # started stops with it.
        try:
            os.killpg(self._popen.pid, sig)
        except ProcessLookupError:
            pass

    def __enter__(self) -> NodeProcess:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()
