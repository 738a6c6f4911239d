"""The parameters of a simulated couch (``couch_sim/plant/params/*.yaml``), without the plant.

The joints' speed and acceleration limits are not plant parameters: they are the couch
model's (``joint_limits`` in couch_kinematics' geometry files), read from the model of
``model`` and ``geometry``, so that the planner and the couch's own trajectory generator
cannot disagree. Apart from ``couch_sim.plant.core`` so that reading the parameters does not
load the compiled plant (numba).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from couch_kinematics.errors import KinematicsError
from couch_kinematics.models import load_model
from couch_sim.errors import ParameterError


@dataclass(frozen=True)
class PlantParameters:
    """Everything that defines a simulated couch; see ``couch_sim/plant/params/*.yaml``."""

    model: str
    step_s: float
    command_delay_s: float
    speed_limit: np.ndarray
    accel_limit: np.ndarray
    kp: np.ndarray
    ki: np.ndarray
    kd: np.ndarray
    derivative_filter_s: float
    force_limit: np.ndarray
    mechanics: dict[str, Any]
    kv: np.ndarray = field(default_factory=lambda: np.zeros(6))
    integrate_while_moving: bool = True
    ka: np.ndarray = field(default_factory=lambda: np.zeros(6))
    extension: dict[str, Any] = field(default_factory=dict)
    refresh_steps: int = 4
    synchronize: bool = True
    geometry: str | None = None
    source: str = ''

    @classmethod
    def load(cls, path: str | Path | None = None, model: str = 'hexapod') -> PlantParameters:
        """Read a parameter file (None: the packaged one of ``model``).

        Raises:
            ParameterError: a missing file or key, or an invalid value.
        """
        if path is None:
            text = (resources.files('couch_sim.plant') / 'params' / f'{model}.yaml').read_text()
            source = f'couch_sim/plant/params/{model}.yaml'
        else:
            try:
                text = Path(path).read_text()
            except OSError as err:
                msg = f'cannot read plant parameters {path}: {err.strerror}'
                raise ParameterError(msg) from err
            source = str(path)
        try:
            data = yaml.safe_load(text)
            return cls.from_dict(data, source)
        except yaml.YAMLError as err:
            msg = f'{source} is not valid YAML: {err}'
            raise ParameterError(msg) from err

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = '') -> PlantParameters:
        """Build from a mapping with the layout of the YAML files."""
        try:
            trajectory, pid = data['trajectory'], data['pid']
            moved = sorted(k for k in trajectory if k.startswith(('speed_limit', 'accel_limit')))
            if moved:
                msg = (f'{source or "plant parameters"}: trajectory.{moved[0]} is no longer read: '
                       'the joints\' speed and acceleration limits are the couch model\'s, in '
                       'its geometry file (joint_limits: max_velocity, max_acceleration)')
                raise ParameterError(msg)
            # One source of truth for the limits: the kinematics model the controller plans with.
            kinematics = load_model(str(data['model']), data.get('geometry'))
            speed, accel = kinematics.velocity_limits, kinematics.acceleration_limits
            def vector(v: Any) -> np.ndarray:
                return np.broadcast_to(np.asarray(v, dtype=np.float64), (6,)).copy()

            params = cls(
                model=str(data['model']),
                step_s=float(data['step_s']),
                command_delay_s=float(data['command_delay_s']),
                speed_limit=vector(speed),
                accel_limit=vector(accel),
                kp=vector(pid['kp']),
                ki=vector(pid['ki']),
                kd=vector(pid['kd']),
                derivative_filter_s=float(pid['derivative_filter_s']),
                force_limit=vector(pid.get('force_limit_n', pid.get('force_limit'))),
                kv=vector(pid.get('kv', 0.0)),
                integrate_while_moving=bool(pid.get('integrate_while_moving', True)),
                ka=vector(pid.get('ka', 0.0)),
                mechanics=dict(data['mechanics']),
                extension=dict(data.get('extension', {})),
                refresh_steps=int(data.get('refresh_steps', 4)),
                synchronize=bool(trajectory.get('synchronize', True)),
                geometry=data.get('geometry'),
                source=source,
            )
        except KinematicsError as err:
            msg = f'{source or "plant parameters"}: {err}'
            raise ParameterError(msg) from err
        except (KeyError, TypeError, ValueError) as err:
            msg = f'{source or "plant parameters"}: missing or malformed {err}'
            raise ParameterError(msg) from err
        params.validate()
        return params

    def validate(self) -> None:
        """Raise ParameterError for values that cannot describe a couch."""
        problems = []
        if not 0.0 < self.step_s <= 0.01:
            problems.append(f'step_s = {self.step_s} (expected 0 < step_s <= 0.01 s)')
        if not 0.0 <= self.command_delay_s <= 2.0:
            problems.append(f'command_delay_s = {self.command_delay_s} (expected 0 ... 2 s)')
        for name in ('speed_limit', 'accel_limit', 'force_limit'):
            values = getattr(self, name)
            if not (np.isfinite(values).all() and (values > 0.0).all()):
                problems.append(f'{name} = {values.tolist()} (expected finite > 0)')
        for name in ('kp', 'ki', 'kd'):
            values = getattr(self, name)
            if not (np.isfinite(values).all() and (values >= 0.0).all()):
                problems.append(f'{name} = {values.tolist()} (expected finite >= 0)')
        if self.refresh_steps < 1:
            problems.append(f'refresh_steps = {self.refresh_steps} (expected >= 1)')
        if problems:
            msg = f'{self.source or "plant parameters"}: ' + '; '.join(problems)
            raise ParameterError(msg)

    def with_values(self, **changes: Any) -> PlantParameters:
        """A copy with some fields replaced (for fits), validated."""
        params = replace(self, **changes)
        params.validate()
        return params

    @property
    def delay_steps(self) -> int:
        """The command delay in whole steps."""
        return int(round(self.command_delay_s / self.step_s))


def default_parameters(model: str = 'hexapod') -> PlantParameters:
    """The packaged parameters of ``model``."""
    return PlantParameters.load(None, model)
