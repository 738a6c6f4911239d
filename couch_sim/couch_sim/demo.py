"""``couch_demo``: the smallest treatment-room run, two processes of the suite talking.

Starts the simulated couch (``couch_plant``, the 1 kHz plant with its internal controller;
``--plant ideal`` for ``couch_ideal_plant``), sends it a setpoint for every joint with
``couch_send_setpoint --wait``, and stops it. Exit status is the client's (0 when the couch
reached the setpoint).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from couch_interfaces import names
from couch_interfaces.processes import NodeProcess, find_executable

#: One setpoint per model: a few mm on each prismatic joint, a degree on each revolute one.
_DEMO_MOVE = {names.JointKind.PRISMATIC: ('--joint-mm', 5.0),
              names.JointKind.REVOLUTE: ('--joint-deg', 1.0)}


def demo_arguments(model: names.CouchModel) -> list[str]:
    """The ``couch_send_setpoint`` arguments that move every joint of ``model``."""
    argv = ['--model', model.value]
    for i, spec in enumerate(names.joint_specs(model), start=1):
        flag, step = _DEMO_MOVE[spec.kind]
        argv += [flag, f'{spec.name}={step * i / 2:g}']
    return argv


def main(argv: Sequence[str] | None = None) -> int:
    """Run the demo."""
    parser = argparse.ArgumentParser(prog='couch_demo', description=__doc__.split('\n')[0])
    parser.add_argument('--model', default='hexapod', choices=[m.value for m in names.CouchModel])
    parser.add_argument('--plant', default='simulated', choices=['simulated', 'ideal'])
    parser.add_argument('--timeout-s', type=float, default=30.0)
    args = parser.parse_args(argv)
    model = names.CouchModel.parse(args.model)

    executable = 'couch_plant' if args.plant == 'simulated' else 'couch_ideal_plant'
    plant = NodeProcess(
        'plant',
        [find_executable('couch_sim', executable), '--ros-args', '-p', f'model:={model.value}'],
    )
    try:
        client = NodeProcess(
            'client',
            [find_executable('couch_controller', 'couch_send_setpoint'),
             *demo_arguments(model), '--wait', '--timeout-s', str(args.timeout_s)],
        )
        try:
            code = client.wait(timeout_s=args.timeout_s + 10.0)
        finally:
            client.stop()
    except KeyboardInterrupt:
        code = 130
    finally:
        plant.stop()
    print(f'couch_demo: {"done" if code == 0 else f"failed (exit {code})"}', file=sys.stderr)
    return code


if __name__ == '__main__':
    raise SystemExit(main())
