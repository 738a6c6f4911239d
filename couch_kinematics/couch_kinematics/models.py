"""The three couch models by name, as in couch_interfaces' ``CouchModel``."""

from __future__ import annotations

from pathlib import Path

from couch_kinematics.base import CouchKinematics
from couch_kinematics.errors import KinematicsError
from couch_kinematics.hexapod import Hexapod
from couch_kinematics.pps import SerialPPS
from couch_kinematics.tilt_roll import TiltRollTable

MODELS: dict[str, type[CouchKinematics]] = {
    'tilt_roll': TiltRollTable,
    'hexapod': Hexapod,
    'pps': SerialPPS,
}


def load_model(name: str, geometry: str | Path | None = None) -> CouchKinematics:
    """Return the kinematics of model ``name`` with a geometry file (None: the default).

    Raises:
        KinematicsError: an unknown model name.
        GeometryError: an unreadable or malformed geometry file.
    """
    try:
        cls = MODELS[name]
    except KeyError as err:
        msg = f'unknown couch model {name!r}; expected one of {", ".join(MODELS)}'
        raise KinematicsError(msg) from err
    return cls(geometry)
