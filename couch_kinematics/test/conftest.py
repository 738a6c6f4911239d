"""Shared helpers of the kinematics tests."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from couch_kinematics.poses import pose_from_correction


@pytest.fixture
def random_poses() -> Callable[..., list[np.ndarray]]:
    """``random_poses(n, translation_m, rotation_deg, seed)``: poses uniform in a box."""

    def make(n: int, translation_m: object, rotation_deg: object, seed: int = 0) -> list[np.ndarray]:
        rng = np.random.default_rng(seed)
        t = np.broadcast_to(np.asarray(translation_m, dtype=float), (3,))
        r = np.radians(np.broadcast_to(np.asarray(rotation_deg, dtype=float), (3,)))
        return [pose_from_correction(rng.uniform(-t, t), rng.uniform(-r, r)) for _ in range(n)]

    return make


def assert_round_trip(model: object, poses: list[np.ndarray], tolerance: float = 1e-9) -> None:
    """IK then FK reproduces every pose within ``tolerance`` m and rad."""
    from couch_kinematics.poses import pose_residual

    worst_m = worst_rad = 0.0
    for pose in poses:
        back = model.forward(model.inverse(pose))  # type: ignore[attr-defined]
        translation_m, rotation_rad = pose_residual(pose, back)
        worst_m, worst_rad = max(worst_m, translation_m), max(worst_rad, rotation_rad)
    assert worst_m < tolerance and worst_rad < tolerance, (worst_m, worst_rad)


DEG = math.pi / 180.0
