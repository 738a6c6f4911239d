"""``couch_demo``: the simulated treatment room (the README's main command).

``couch_demo`` (``--scenario room``, the default) runs the scenario of
``couch_sim.room.scenario``: the room with the Protura-type hexapod behind the serial bridge
(``--hardware plant`` for the plant node), setup correction with image verification, a real
liver trace tracked for ``--trace-s`` seconds, everything recorded, then the bag report and
the result. ``--scenario setpoint`` is the smallest run: the simulated couch
(``couch_plant``; ``--plant ideal`` for ``couch_ideal_plant``) and one setpoint for every
joint with ``couch_send_setpoint --wait``. Exit status 0 on success.
"""

from __future__ import annotations

import argparse
import sys
import textwrap
from collections.abc import Sequence

from couch_interfaces import names
from couch_interfaces.processes import NodeProcess, find_executable

#: What --help says it does, and its example command line.
_SUMMARY = (
    'The simulated treatment room. --scenario room (the default): the Protura-type hexapod '
    'behind the serial bridge (--hardware plant for the plant node), setup correction with '
    'image verification, a real liver trace tracked for --trace-s seconds, everything '
    'recorded, then the bag report and the result. --scenario setpoint: the simulated couch'
    ' (--plant ideal for couch_ideal_plant) and one setpoint for every joint. Exit status 0'
    ' on success.'
)
_EXAMPLE = 'couch_demo --scenario setpoint --model pps --plant ideal'

#: One setpoint per model: a few mm on each prismatic joint, a degree on each revolute one.
_DEMO_MOVE = {names.JointKind.PRISMATIC: ('--joint-mm', 5.0),
              names.JointKind.REVOLUTE: ('--joint-deg', 1.0)}


#: Where the demo writes its bag, report and result unless ``--out`` says otherwise (relative
#: to the working directory; git-ignored in the checkout).
DEFAULT_OUT = 'out/demo'


def demo_arguments(model: names.CouchModel) -> list[str]:
    """The ``couch_send_setpoint`` arguments that move every joint of ``model``."""
    argv = ['--model', model.value]
    for i, spec in enumerate(names.joint_specs(model), start=1):
        flag, step = _DEMO_MOVE[spec.kind]
        argv += [flag, f'{spec.name}={step * i / 2:g}']
    return argv


def main(argv: Sequence[str] | None = None) -> int:
    """Run the demo."""
    parser = argparse.ArgumentParser(
        prog='couch_demo', description=textwrap.fill(_SUMMARY, 88),
        epilog=f'example:\n  {_EXAMPLE}', formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--scenario', default='room', choices=['room', 'setpoint'])
    parser.add_argument('--model', default='hexapod', choices=[m.value for m in names.CouchModel])
    parser.add_argument('--hardware', default='bridge', choices=['bridge', 'plant'])
    parser.add_argument('--trace-s', type=float, default=60.0, help='seconds of trace tracked')
    parser.add_argument('--out', help=f'output folder (default: {DEFAULT_OUT}/<time>)')
    parser.add_argument('--verbose', action='store_true', help="show every node's log")
    parser.add_argument('--plant', default='simulated', choices=['simulated', 'ideal'],
                        help='setpoint scenario: which plant')
    parser.add_argument('--timeout-s', type=float, default=30.0,
                        help='setpoint scenario: how long to wait for the couch, s')
    args = parser.parse_args(argv)
    model = names.CouchModel.parse(args.model)
    from couch_interfaces.node_support import isolate_domain
    claim = isolate_domain(lambda text: print(f'couch_demo: {text}', flush=True))
    try:
        return _run(args, model)
    finally:
        if claim is not None:
            claim.release()


def _run(args: argparse.Namespace, model: names.CouchModel) -> int:
    if args.scenario == 'room':
        import time
        from pathlib import Path

        from couch_sim.room.scenario import run_room_demo
        out = Path(args.out) if args.out else \
            Path(DEFAULT_OUT) / time.strftime('%Y%m%d_%H%M%S')
        return run_room_demo(model.value, args.hardware, out, args.trace_s, 90.0, args.verbose)

    executable = 'couch_plant' if args.plant == 'simulated' else 'couch_ideal_plant'
    # The simulated couch at the room's priority (room.yaml), sleeping between its steps: at
    # the default policy, beside real-time processes, its middleware took the client's arms
    # more than their 0.1 s late, and it rightly braked.
    realtime = (['-p', 'thread_priority:=50', '-p', 'busy_wait_s:=0.0']
                if executable == 'couch_plant' else [])
    plant = NodeProcess(
        'plant',
        [find_executable('couch_sim', executable), '--ros-args', '-p', f'model:={model.value}',
         *realtime],
    )
    try:
        client = NodeProcess(
            'client',
            [find_executable('couch_controller', 'couch_send_setpoint'),
             *demo_arguments(model), '--wait', '--timeout-s', str(args.timeout_s),
             # The room's commanders' priority: its arms last 0.1 s (a loaded machine held
             # the client up for longer, and the plant rightly braked).
             '--thread-priority', '40'],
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
