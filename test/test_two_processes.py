"""Two processes of the suite exchange JointStates across processes on an isolated domain."""

from __future__ import annotations

import os
from collections.abc import Callable

from couch_interfaces.processes import NodeProcess


def _client_args(*joints: str) -> list[str]:
    return ['--model', 'hexapod', *joints, '--wait', '--timeout-s', '15']


def test_setpoint_goes_out_and_joint_states_come_back(
    suite_process: Callable[..., NodeProcess],
) -> None:
    plant = suite_process('couch_sim', 'couch_ideal_plant')
    client = suite_process(
        'couch_controller', 'couch_send_setpoint',
        *_client_args('--joint-mm', 'base_leg_2=7.5', '--joint', 'base_leg_6=-0.002'),
    )
    assert client.wait(timeout_s=60) == 0, client.output()
    assert 'base_leg_2=0.0075' in client.output()
    assert 'base_leg_6=-0.002' in client.output()
    assert 'settled' in client.output()
    assert plant.returncode is None, plant.output()


def test_processes_on_another_domain_do_not_answer(
    suite_process: Callable[..., NodeProcess], domain_id: int
) -> None:
    other = dict(os.environ, ROS_DOMAIN_ID=str(domain_id % 100 + 1))
    suite_process('couch_sim', 'couch_ideal_plant', env=other)
    client = suite_process(
        'couch_controller', 'couch_send_setpoint',
        '--model', 'hexapod', '--joint-mm', 'base_leg_1=1', '--timeout-s', '2',
    )
    assert client.wait(timeout_s=60) == 1
    assert 'no /couch/joint_states within 2 s' in client.output()
