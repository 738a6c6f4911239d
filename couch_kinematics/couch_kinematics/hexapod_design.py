"""How the default hexapod geometry was designed, and the checks it must pass.

Jöhl et al. give no dimensions of the Protura. Its Table 1 does fix how fast the base-leg
joints move for a given platform speed: max over legs of base-leg speed ÷ platform speed is
20.09/20.21 = 0.99 for the longitudinal (x) chirp, 19.37/18.62 = 1.04 for the vertical (z)
chirp and 18.79/14.77 = 1.27 for both at once (xz, platform speed per direction). The paper
also says that legs 1 and 4 sit at the short ends of the platform and push it laterally,
their base joints moving to different places during a vertical motion.

The layout below follows that: legs 1 and 4 at the two ends slide laterally (+X) and lean
in the X–Z plane, so that du/dz = H_end/Δ_end ≈ 1.04; legs 2, 3, 5, 6 on the long sides
slide longitudinally (±Y) and lean in the Y–Z plane (splayed outward a little), so that
du/dy = ±1 and du/dz = ±H_side/Δ_side = ±0.27, which makes the combined y+z ratio
1 + 0.27 = 1.27 on two of them. The side legs diverge (front base joints further front,
back ones further back) so that no legs cross, and the layout is mirror-symmetric about
the Y–Z plane except for the two end legs, which lean the same way: a layout with a
180° turn symmetry (leg i+3 = leg i turned) is singular at every pose, since three leg
pairs cannot hold the four twists (x, y, roll, pitch) that such a turn reverses. End legs
have their base joints lower than the side legs so that ±50 mm and ±3° about the
isocentre stay clear of the singularities.

Run ``python -m couch_kinematics.hexapod_design`` to print the geometry as YAML together
with the checks: the three speed ratios, and over the box of ±50 mm and ±3° (all 64 corners
and 2000 random poses inside) the smallest leg–slide cosine, the largest slider travel and
the largest condition number of the Jacobian (rotations scaled by 1 m).
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import asdict, dataclass

import numpy as np
import yaml

from couch_kinematics.hexapod import Hexapod
from couch_kinematics.poses import pose_from_correction

#: Table 1 of Jöhl et al.: base-leg speed / platform speed, (x, z, xz) chirps.
PAPER_SPEED_RATIOS = {'longitudinal': 20.09 / 20.21, 'vertical': 19.37 / 18.62, 'both': 18.79 / 14.77}


@dataclass(frozen=True)
class Layout:
    """The free parameters of the layout, m (iec_fixed, zero pose)."""

    platform_centre_m: tuple[float, float, float] = (0.0, -0.32, -0.37)
    end_joint_offset_m: float = 0.32  # |Y| of legs 1 and 4 from the platform centre
    end_height_m: float = 0.40  # platform joint above base joint, legs 1 and 4
    end_ratio: float = 0.97  # du/dz of legs 1 and 4 at home (1.04 is reached 10 mm up)
    side_joint_offset_m: tuple[float, float] = (0.30, 0.31)  # (|X|, |Y|) of legs 2, 3, 5, 6
    side_height_m: float = 0.235
    side_ratio: float = 0.285  # |du/dz| of legs 2, 3, 5, 6 at home
    side_splay_m: float = 0.02  # base joints of legs 2, 3, 5, 6 this much further out in |X|

    def geometry(self) -> dict[str, list[list[float]]]:
        """Platform joints, base joints and slide directions of the six legs."""
        centre = np.array(self.platform_centre_m)
        e = self.end_joint_offset_m
        sx, sy = self.side_joint_offset_m
        he, hs, splay = self.end_height_m, self.side_height_m, self.side_splay_m
        de, ds = he / self.end_ratio, hs / self.side_ratio
        x, y = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
        # (platform joint offset from the centre, leg vector J - B, slide direction)
        legs = [
            ((0.0, e), (de, 0.0, he), x),  # 1: front end
            ((sx, sy), (-splay, -ds, hs), y),  # 2: right front, base further front
            ((sx, -sy), (-splay, ds, hs), y),  # 3: right back, base further back
            ((0.0, -e), (de, 0.0, he), x),  # 4: back end, leaning as leg 1
            ((-sx, -sy), (splay, ds, hs), -y),  # 5: left back, base further back
            ((-sx, sy), (splay, -ds, hs), -y),  # 6: left front, base further front
        ]
        platform = [centre + np.array([jx, jy, 0.0]) for (jx, jy), _, _ in legs]
        base = [p - np.array(v) for p, (_, v, _) in zip(platform, legs)]

        def rnd(arrays: list[np.ndarray]) -> list[list[float]]:
            return [[round(float(v), 6) + 0.0 for v in a] for a in arrays]

        return {
            'platform_joints_m': rnd(platform),
            'base_joints_m': rnd(base),
            'slide_directions': rnd([d for _, _, d in legs]),
        }


def speed_ratios(hexapod: Hexapod, amplitude_m: float = 0.01) -> dict[str, float]:
    """Max over legs and over a ±amplitude sweep of |du/ds| for unit platform speed.

    Directions (Jöhl's chirps in ``iec_fixed``): longitudinal = +Y, vertical = +Z, both =
    +Y and +Z together (platform speed per direction).
    """
    directions = {'longitudinal': (0.0, 1.0, 0.0), 'vertical': (0.0, 0.0, 1.0), 'both': (0.0, 1.0, 1.0)}
    out = {}
    for name, direction in directions.items():
        v = np.array([*direction, 0.0, 0.0, 0.0])
        worst = 0.0
        for s in np.linspace(-amplitude_m, amplitude_m, 21):
            pose = pose_from_correction(s * v[:3], [0.0, 0.0, 0.0])
            worst = max(worst, float(np.abs(hexapod.jacobian(pose) @ v).max()))
        out[name] = worst
    return out


def box_metrics(
    hexapod: Hexapod, translation_m: float = 0.05, rotation_deg: float = 3.0, samples: int = 2000
) -> dict[str, float]:
    """Worst cases over the box of ±translation and ±rotation (corners and random poses)."""
    rng = np.random.default_rng(0)
    rot = math.radians(rotation_deg)
    corners = [np.array(c) for c in itertools.product((-1.0, 1.0), repeat=6)]
    randoms = list(rng.uniform(-1.0, 1.0, (samples, 6)))
    scale = np.diag([1.0, 1.0, 1.0, 1.0, 1.0, 1.0])  # rotations in rad times 1 m
    min_cosine, max_travel, max_cond = math.inf, 0.0, 0.0
    for c in corners + randoms:
        pose = pose_from_correction(c[:3] * translation_m, c[3:] * rot)
        u = hexapod.inverse(pose)
        v = hexapod.leg_vectors(pose, u)
        cosine = np.abs(np.einsum('ij,ij->i', v, hexapod.slide_directions)) / hexapod.leg_lengths_m
        min_cosine = min(min_cosine, float(cosine.min()))
        max_travel = max(max_travel, float(np.abs(u).max()))
        max_cond = max(max_cond, float(np.linalg.cond(hexapod.jacobian(pose) @ scale)))
    return {'min_leg_slide_cosine': min_cosine, 'max_slider_travel_m': max_travel,
            'max_condition_number': max_cond}


def main() -> None:
    """Print the default layout as YAML, and its checks as JSON."""
    layout = Layout()
    geometry = layout.geometry()
    hexapod = Hexapod(overrides=geometry)
    report = {
        'layout': asdict(layout),
        'speed_ratios': speed_ratios(hexapod),
        'paper_speed_ratios': PAPER_SPEED_RATIOS,
        'box_50mm_3deg': box_metrics(hexapod),
        'leg_lengths_m': hexapod.leg_lengths_m.tolist(),
    }
    print(yaml.safe_dump(geometry, default_flow_style=None, sort_keys=False))
    print(json.dumps(report, indent=2))


if __name__ == '__main__':
    main()
