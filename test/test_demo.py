"""The README's main job runs and ends cleanly."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from couch_interfaces.environment import suite_environment


@pytest.mark.parametrize(('model', 'plant', 'own_domain'),
                         [('hexapod', 'simulated', False), ('pps', 'ideal', True)])
def test_demo_moves_the_couch_and_exits_zero(model: str, plant: str, own_domain: bool) -> None:
    """The demo runs; left to choose, it takes a domain of its own and says which."""
    demo = Path(sys.executable).parent / 'couch_demo'
    env = suite_environment()
    if own_domain:
        del env['ROS_DOMAIN_ID']
    result = subprocess.run(
        [str(demo), '--scenario', 'setpoint', '--model', model, '--plant', plant],
        env=env,
        capture_output=True, text=True, timeout=120, check=False,
    )
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    assert '[client] settled' in output
    assert 'couch_demo: done' in output
    found = re.search(r'couch_demo: ROS domain id (\d+) \((.*?)\)', output)
    assert found, output
    if own_domain:
        assert found.group(1) != os.environ['ROS_DOMAIN_ID'], output
        assert 'a free one' in found.group(2)
    else:
        assert found.group(1) == os.environ['ROS_DOMAIN_ID']
        assert 'from ROS_DOMAIN_ID' in found.group(2)
