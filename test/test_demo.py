"""The README's main job runs and ends cleanly."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from couch_interfaces.environment import suite_environment


@pytest.mark.parametrize(('model', 'plant'), [('hexapod', 'simulated'), ('pps', 'ideal')])
def test_demo_moves_the_couch_and_exits_zero(model: str, plant: str) -> None:
    demo = Path(sys.executable).parent / 'couch_demo'
    result = subprocess.run(
        [str(demo), '--scenario', 'setpoint', '--model', model, '--plant', plant],
        env=suite_environment(),
        capture_output=True, text=True, timeout=120, check=False,
    )
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    assert '[client] settled' in output
    assert 'couch_demo: done' in output
