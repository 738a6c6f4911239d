"""Reading geometry files (YAML): the defaults ship with the package, users may pass their own."""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from couch_kinematics.errors import GeometryError


def load_geometry(path: str | Path | None, default: str) -> tuple[dict[str, Any], str]:
    """Return the parsed YAML mapping and where it came from.

    Args:
        path: a user's file, or None for the packaged default.
        default: the packaged file's name in ``couch_kinematics/geometry/``.

    Raises:
        GeometryError: a missing file, a YAML syntax error, or a top level that is not a
            mapping.
    """
    if path is None:
        source = resources.files('couch_kinematics') / 'geometry' / default
        text = source.read_text()
        origin = f'couch_kinematics/geometry/{default}'
    else:
        try:
            text = Path(path).read_text()
        except OSError as err:
            msg = f'cannot read geometry file {path}: {err.strerror}'
            raise GeometryError(msg) from err
        origin = str(path)
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        msg = f'{origin} is not valid YAML: {err}'
        raise GeometryError(msg) from err
    if not isinstance(data, dict):
        msg = f'{origin}: expected a mapping at the top level, got {type(data).__name__}'
        raise GeometryError(msg)
    return data, origin


def array(data: dict[str, Any], key: str, shape: tuple[int, ...], origin: str) -> np.ndarray:
    """Return ``data[key]`` as a finite float64 array of ``shape``.

    Raises:
        GeometryError: a missing key, another shape, or a non-finite number.
    """
    if key not in data:
        msg = f'{origin}: missing {key!r}'
        raise GeometryError(msg)
    try:
        value = np.asarray(data[key], dtype=np.float64)
    except (TypeError, ValueError) as err:
        msg = f'{origin}: {key!r} must be numbers, got {data[key]!r}'
        raise GeometryError(msg) from err
    if value.shape != shape:
        msg = f'{origin}: {key!r} must have shape {shape}, got {value.shape}'
        raise GeometryError(msg)
    if not np.isfinite(value).all():
        msg = f'{origin}: {key!r} has non-finite values: {value.tolist()}'
        raise GeometryError(msg)
    return value


def limit_pair(data: dict[str, Any], key: str, origin: str, scale: float = 1.0) -> tuple[float, float]:
    """Return ``data['limits'][key]`` as (low, high) times ``scale`` (e.g. deg → rad).

    Raises:
        GeometryError: a missing or malformed limit, or low >= high.
    """
    limits = data.get('limits')
    if not isinstance(limits, dict) or key not in limits:
        msg = f'{origin}: missing limits.{key}'
        raise GeometryError(msg)
    try:
        low, high = (float(v) * scale for v in limits[key])
    except (TypeError, ValueError) as err:
        msg = f'{origin}: limits.{key} must be [low, high], got {limits[key]!r}'
        raise GeometryError(msg) from err
    if not (math.isfinite(low) and math.isfinite(high) and low < high):
        msg = f'{origin}: limits.{key} must have finite low < high, got {limits[key]!r}'
        raise GeometryError(msg)
    return low, high


def motion_limits(data: dict[str, Any], key: str, origin: str) -> tuple[float, float]:
    """Return ``data['joint_limits'][key]``'s (``max_velocity``, ``max_acceleration``).

    The names are ros2_control's (``joint_limits``); the values are SI in the joint's unit
    (m/s and m/s², or rad/s and rad/s²).

    Raises:
        GeometryError: a missing joint or value, or one that is not finite and > 0.
    """
    limits = data.get('joint_limits')
    if not isinstance(limits, dict) or not isinstance(limits.get(key), dict):
        msg = f'{origin}: missing joint_limits.{key} (max_velocity, max_acceleration)'
        raise GeometryError(msg)
    out = []
    for name in ('max_velocity', 'max_acceleration'):
        raw = limits[key].get(name)
        try:
            value = float(raw)
        except (TypeError, ValueError) as err:
            msg = f'{origin}: joint_limits.{key}.{name} must be a number, got {raw!r}'
            raise GeometryError(msg) from err
        if not (math.isfinite(value) and value > 0.0):
            msg = f'{origin}: joint_limits.{key}.{name} must be finite and > 0, got {raw!r}'
            raise GeometryError(msg)
        out.append(value)
    return out[0], out[1]
