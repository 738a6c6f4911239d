"""The controller's errors: one root, and each core raises its own kind."""

from __future__ import annotations

import math

import numpy as np
import pytest

from couch_controller import errors
from couch_controller.correction import CorrectionPlanner
from couch_controller.errors import (
    ControllerError,
    CorrectionRejected,
    MeasurementError,
    MotionRefused,
    SetpointError,
    SettingsError,
)
from couch_controller.motion import JointMove, KeepOutZone, Supervisor
from couch_controller.prediction import make_predictor, predictor_name
from couch_controller.send_setpoint import parse_assignment
from couch_controller.tracking import TrackingController
from couch_controller.tumour_input import TumourLimits
from couch_interfaces.errors import ContractError
from couch_kinematics.models import load_model


@pytest.mark.parametrize('error', [SettingsError, MeasurementError, CorrectionRejected,
                                   MotionRefused, SetpointError])
def test_every_error_of_the_package_has_the_one_root(error: type[Exception]) -> None:
    assert issubclass(error, ControllerError)
    # Refused values are ValueErrors too, as before the hierarchy; a refused motion is not.
    assert issubclass(error, ValueError) is (error is not MotionRefused)


def test_the_module_defines_no_error_outside_the_root() -> None:
    defined = [v for v in vars(errors).values() if isinstance(v, type) and issubclass(v, Exception)
               and v.__module__ == errors.__name__]
    assert len(defined) == 6 and all(issubclass(e, ControllerError) for e in defined)


def test_settings_refused_with_the_value() -> None:
    with pytest.raises(SettingsError, match='unknown tracking direction'):
        TrackingController(make_predictor('none'), ('sideways',))
    with pytest.raises(SettingsError, match='lead fraction 2.0 outside'):
        TrackingController(make_predictor('none'), lead_fraction=2.0)
    with pytest.raises(SettingsError, match="unknown predictor 'kalman'"):
        predictor_name('kalman')
    with pytest.raises(SettingsError, match='tumour limit noise_m must be a finite number'):
        TumourLimits(noise_m=math.nan)
    with pytest.raises(SettingsError, match='speed and acceleration limits must be positive'):
        JointMove(np.zeros(6), np.ones(6), np.zeros(6), np.ones(6))
    with pytest.raises(SettingsError, match='not a motion mode'):
        Supervisor().begin(0.0, Supervisor().state)


def test_a_re_raised_error_keeps_its_cause() -> None:
    with pytest.raises(SettingsError, match="keep-out zone .*'low_m'") as caught:
        KeepOutZone.from_dict({'name': 'floor', 'high_m': [1, 1, 1]})
    assert isinstance(caught.value.__cause__, KeyError)
    kinematics = load_model('pps')
    planner = CorrectionPlanner(kinematics, kinematics.velocity_limits,
                                kinematics.acceleration_limits)
    far = np.eye(4)
    far[2, 3] = 0.09  # within the magnitude limit, beyond the vertical stroke from its end
    start = kinematics.inverse(np.eye(4))
    start_pose = np.eye(4)
    start_pose[2, 3] = 0.3
    with pytest.raises(CorrectionRejected, match='out of reach') as caught:
        planner.plan(far, start_pose, start, 0.0)
    assert caught.value.__cause__ is not None
    with pytest.raises(CorrectionRejected, match='malformed correction') as caught:
        planner.plan(np.full((4, 4), math.nan), np.eye(4), start, 0.0)
    assert caught.value.__cause__ is not None


def test_a_predictor_refuses_a_measurement_as_a_measurement_error() -> None:
    predictor = make_predictor('velocity')
    predictor.update(1.0, np.zeros(3))
    with pytest.raises(MeasurementError, match='not after the last one'):
        predictor.update(1.0, np.zeros(3))
    with pytest.raises(MeasurementError, match='non-finite'):
        make_predictor('none').update(2.0, np.array([math.nan, 0.0, 0.0]))


def test_a_bad_setpoint_assignment_is_a_contract_error_too() -> None:
    with pytest.raises(SetpointError, match='expected NAME=VALUE') as caught:
        parse_assignment('vertical', 1e-3)
    assert isinstance(caught.value, ContractError)
