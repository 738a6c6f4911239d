"""The README's examples run as written, from a checkout.

Each ``sh`` block of the user's guide runs as one bash script with job control on (as in a
terminal: ``&`` starts a job in its own process group that Ctrl-C, SIGINT, reaches), in a
scratch folder that has the checkout's ``data/``, ``bench/`` and ``.venv/`` (so ``out/`` lands there, not
in the checkout). A line marked ``# Ctrl-C stops it`` runs until the test sends it SIGINT; the
jobs a block leaves in the background get SIGINT at its end, as a user closing the terminal
would. Every block must exit 0, every job must end on SIGINT with exit 0, and nothing may
print a traceback.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from couch_interfaces.environment import suite_environment
from couch_interfaces.processes import clean_shared_memory, processes_with_environment

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / 'README.md'
#: Blocks not run here: the set-up commands (the whole suite) and the full Jazzy install.
SKIP = re.compile(r'^make (demo|test)|ros2 (run|launch)|colcon build', re.M)
CTRL_C = '# Ctrl-C stops it'
#: How long a line that runs until Ctrl-C runs before the test presses it, s.
RUN_BEFORE_CTRL_C_S = 5


def shell_blocks() -> list[tuple[int, str]]:
    """(line number, text) of every ``sh`` block of the README."""
    blocks, lines = [], README.read_text(encoding='utf-8').splitlines()
    start = None
    for number, line in enumerate(lines, start=1):
        if start is None and line.strip() == '```sh':
            start = number
        elif start is not None and line.strip() == '```':
            blocks.append((start, '\n'.join(lines[start:number - 1])))
            start = None
    return blocks


def script(block: str) -> str:
    """The block as a bash script that ends by itself."""
    # At the end, or when a line fails: Ctrl-C for every job still running (all of them,
    # whatever happened), then each must have ended cleanly.
    out = ['set -em',
           'cleanup() { status=$?; set +e; jobs=$(jobs -p);'
           ' for pid in $jobs; do kill -INT -- "-$pid"; done; failed=0;'
           ' for pid in $jobs; do wait "$pid" || failed=1; done;'
           ' [ "$status" -ne 0 ] && exit "$status"; exit "$failed"; }',
           'trap cleanup EXIT']
    for line in block.replace('\\\n', ' ').splitlines():
        if CTRL_C in line:
            command = line.split(CTRL_C)[0].rstrip().rstrip('#').rstrip()
            out += [f'{command} &', f'sleep {RUN_BEFORE_CTRL_C_S}', 'kill -INT %+', 'wait %+']
        else:
            out.append(line)
    return '\n'.join(out) + '\n'


def leftovers() -> list[tuple[int, str]]:
    """Processes of this test worker's ROS environment (its unique ROS_LOG_DIR) still alive."""
    return processes_with_environment('ROS_LOG_DIR', os.environ['ROS_LOG_DIR'])


def runnable() -> list[tuple[int, str]]:
    return [(n, b) for n, b in shell_blocks() if not SKIP.search(b)]


def test_the_readme_has_runnable_examples() -> None:
    blocks = runnable()
    assert len(blocks) >= 6, blocks
    assert any(CTRL_C in b for _, b in blocks)


@pytest.mark.long
@pytest.mark.parametrize(('line', 'block'), runnable(), ids=lambda v: f'line{v}' if isinstance(v, int) else '')
def test_readme_example_runs_as_written(line: int, block: str, tmp_path: Path) -> None:
    (tmp_path / 'data').symlink_to(ROOT / 'data')
    (tmp_path / 'bench').symlink_to(ROOT / 'bench')  # the study files
    (tmp_path / '.venv').symlink_to(Path(sys.executable).parent.parent)
    try:
        result = subprocess.run(['bash', '-c', script(block)], cwd=tmp_path,
                                env=suite_environment(), capture_output=True, text=True,
                                timeout=240, check=False)
    finally:
        # The block's jobs lead process groups of their own, out of the leak check's sight:
        # whatever the block did, nothing of it may outlive the test.
        left = leftovers()
        for pid, _ in left:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        if left:
            time.sleep(0.5)
            clean_shared_memory()
    output = result.stdout + result.stderr
    assert result.returncode == 0, f'README line {line}:\n{block}\n---\n{output}'
    assert 'Traceback' not in output, output
    assert not left, left
