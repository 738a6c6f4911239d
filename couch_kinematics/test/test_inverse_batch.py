"""inverse_batch of every model: the joints of inverse, pose by pose, and a refusal that names
the first bad pose (the hexapod's is vectorized, the others' is CouchKinematics' default)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from couch_kinematics.errors import InvalidPoseError, KinematicsError
from couch_kinematics.models import MODELS, load_model
from couch_kinematics.poses import pose_from_correction


@pytest.mark.parametrize('model', MODELS)
def test_inverse_batch_is_inverse_pose_by_pose(model: str,
                                               random_poses: Callable[..., list[np.ndarray]]) -> None:
    kinematics = load_model(model)
    poses = random_poses(50, 0.02, 1.0, seed=7)
    expected = np.stack([kinematics.inverse(pose) for pose in poses])
    np.testing.assert_allclose(kinematics.inverse_batch(np.stack(poses)), expected, rtol=0, atol=1e-14)


@pytest.mark.parametrize('model', MODELS)
def test_inverse_batch_names_the_first_bad_pose(model: str) -> None:
    kinematics = load_model(model)
    good = pose_from_correction([0.01, 0.0, 0.0], [0.0, 0.0, 0.0])
    # Beyond the hexapod's sliders, the PPS's pitch and the tilt-and-roll table's tilt.
    out_of_range = pose_from_correction([0.0, 0.4, 0.0], np.radians([0.0, 10.0, 0.0]))
    with pytest.raises(KinematicsError, match=r'^poses\[1\]: '):
        kinematics.inverse_batch(np.stack([good, out_of_range, out_of_range]))
    with pytest.raises(InvalidPoseError, match=r'expected shape \(n, 4, 4\)'):
        kinematics.inverse_batch(good)
