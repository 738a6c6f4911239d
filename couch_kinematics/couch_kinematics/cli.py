"""``couch_correct``: setpoints for a 6-DOF setup correction, with a forward check.

    couch_correct --model hexapod --translation-mm 2 -1 0.5 --rotation-deg 1 0.5 -0.3 [--json]

The correction is a rigid transform in ``iec_fixed`` (p' = R·p + t) applied to the table
top from its zero position; the rotation is given as isocentric rotation, pitch and roll
(intrinsic Z, X', Y''), in degrees. Prints the joint setpoints (SI) and the residual of
forward kinematics against the requested pose. Exits with status 2 and one line on stderr
for an invalid or out-of-range correction.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import textwrap
from collections.abc import Sequence

import numpy as np

from couch_kinematics.errors import KinematicsError
from couch_kinematics.models import MODELS, load_model
from couch_kinematics.poses import pose_from_correction, pose_residual

#: What --help says it does, and its example command line.
_SUMMARY = (
    'Joint setpoints of a couch model for a 6-DOF setup correction, with a forward check, '
    'without ROS. The correction is a rigid transform in iec_fixed applied to the table top'
    ' from its zero position, the rotation given as isocentric rotation, pitch and roll '
    "(intrinsic Z, X', Y'') in degrees. Prints the joint setpoints (SI) and the residual of"
    ' forward kinematics against the requested pose; exit status 2 and one line on stderr '
    'for an invalid or out-of-range correction.'
)
_EXAMPLE = ('couch_correct --model hexapod --translation-mm 2 -1 0.5'
            ' --rotation-deg 1 0.5 -0.3 --json')

EXIT_INVALID = 2


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    parser = argparse.ArgumentParser(
        prog='couch_correct', description=textwrap.fill(_SUMMARY, 88),
        epilog=f'example:\n  {_EXAMPLE}', formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--model', required=True, choices=list(MODELS))
    parser.add_argument('--translation-mm', type=float, nargs=3, required=True,
                        metavar=('X', 'Y', 'Z'))
    parser.add_argument('--rotation-deg', type=float, nargs=3, required=True,
                        metavar=('ROT', 'PITCH', 'ROLL'))
    parser.add_argument('--geometry', help='geometry YAML file (default: the packaged one)')
    parser.add_argument('--json', action='store_true', help='print one JSON object')
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the tool; 0 on success, 2 for an invalid or out-of-range correction."""
    args = build_parser().parse_args(argv)
    try:
        model = load_model(args.model, args.geometry)
        pose = pose_from_correction(
            np.array(args.translation_mm) * 1e-3, np.radians(args.rotation_deg)
        )
        joints = model.inverse(pose)
        translation_m, rotation_rad = pose_residual(pose, model.forward(joints))
    except KinematicsError as err:
        print(f'couch_correct: {err}', file=sys.stderr)
        return EXIT_INVALID
    setpoints = model.joint_dict(joints)
    if args.json:
        print(json.dumps({
            'model': model.model,
            'setpoints': setpoints,
            'residual': {'translation_m': translation_m, 'rotation_rad': rotation_rad},
            'geometry': model.geometry(),
        }))
        return 0
    print(f'{model.model} setpoints:')
    for (name, value), unit in zip(setpoints.items(), model.joint_units):
        human = f'{value * 1e3:+.4f} mm' if unit == 'm' else f'{math.degrees(value):+.5f} deg'
        print(f'  {name:<14} {value:+.9f} {unit:<3}  ({human})')
    print(f'forward check: residual {translation_m:.3g} m, {rotation_rad:.3g} rad')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
