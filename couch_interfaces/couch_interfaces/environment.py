"""The environment every process of the suite runs with.

Plain Python. ``suite_environment`` is for starting child processes, ``apply_suite_defaults``
for the current one (each node's ``main`` calls it before ``rclpy.init``):

- ``ROS_AUTOMATIC_DISCOVERY_RANGE`` defaults to ``LOCALHOST``: ROS 2's default (SUBNET)
  multicasts on the network card, and the suite's traffic stays on this machine unless the
  user sets the variable.
- ``OPENBLAS_NUM_THREADS`` defaults to 1: numpy's OpenBLAS starts a thread per core when
  numpy is imported, and they spin for a while. That is 0.2 s of CPU for each process
  (an executable takes 0.5–0.7 s to import), and the suite starts hundreds of processes on
  a machine whose cores its nodes share; its linear algebra is on small matrices. It only
  counts if set before numpy loads: for a child, and for an executable itself
  (``couch_interfaces.entry`` sets it before importing the executable's module).
- The Fast DDS profile: Jazzy's Fast DDS 2 reads ``FASTRTPS_DEFAULT_PROFILES_FILE`` (Fast
  DDS 3 reads ``FASTDDS_DEFAULT_PROFILES_FILE``). A file named in either is the user's and is
  kept (one named only in the Fast DDS 3 variable is copied into the Fast DDS 2 one, which
  would otherwise ignore it); with neither, both name the suite's profile,
  ``fastdds_profile.xml`` beside this module: participants announce themselves every 0.5 s
  instead of 3 s, so that one joining a running system matches within about half a second
  instead of up to 3 s (``bench/bench_discovery.py``). Other middlewares ignore both.
- ``ROS_LOG_DIR`` defaults to ROS's own place (``$ROS_HOME/log`` or ``~/.ros/log``) when that
  is writable, else to a folder in the temporary directory: ``rclpy.init`` fails without a
  writable log directory.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping, MutableMapping
from pathlib import Path

DISCOVERY_RANGE_VAR = 'ROS_AUTOMATIC_DISCOVERY_RANGE'
DEFAULT_DISCOVERY_RANGE = 'LOCALHOST'
LOG_DIR_VAR = 'ROS_LOG_DIR'
BLAS_THREADS_VAR = 'OPENBLAS_NUM_THREADS'
DEFAULT_BLAS_THREADS = '1'
FASTDDS2_PROFILES_VAR = 'FASTRTPS_DEFAULT_PROFILES_FILE'  # read by Fast DDS 2 (Jazzy)
FASTDDS3_PROFILES_VAR = 'FASTDDS_DEFAULT_PROFILES_FILE'  # read by Fast DDS 3
#: The suite's Fast DDS participant profile (installed with the package).
FASTDDS_PROFILE = Path(__file__).with_name('fastdds_profile.xml')


def _writable_dir(path: Path) -> bool:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return os.access(path, os.W_OK | os.X_OK)


def default_log_dir(env: Mapping[str, str]) -> str:
    """Return the log folder to use when ``ROS_LOG_DIR`` is not set in ``env``."""
    candidates = []
    if env.get('ROS_HOME'):
        candidates.append(Path(env['ROS_HOME']) / 'log')
    if env.get('HOME'):
        candidates.append(Path(env['HOME']) / '.ros' / 'log')
    for candidate in candidates:
        if _writable_dir(candidate):
            return str(candidate)
    fallback = Path(tempfile.gettempdir()) / f'couch-ros-log-{os.getuid()}'
    fallback.mkdir(parents=True, exist_ok=True)
    return str(fallback)


def _fill_defaults(env: MutableMapping[str, str]) -> None:
    if not env.get(DISCOVERY_RANGE_VAR):
        env[DISCOVERY_RANGE_VAR] = DEFAULT_DISCOVERY_RANGE
    if not env.get(LOG_DIR_VAR):
        env[LOG_DIR_VAR] = default_log_dir(env)
    if not env.get(FASTDDS2_PROFILES_VAR):
        env[FASTDDS2_PROFILES_VAR] = env.get(FASTDDS3_PROFILES_VAR) or str(FASTDDS_PROFILE)
    if not env.get(FASTDDS3_PROFILES_VAR):
        env[FASTDDS3_PROFILES_VAR] = env[FASTDDS2_PROFILES_VAR]
    set_blas_default(env)


def set_blas_default(env: MutableMapping[str, str]) -> None:
    """One BLAS thread unless ``env`` names a number (no other default: this runs before an
    executable's imports, where creating a log folder would be a side effect of ``--help``)."""
    if not env.get(BLAS_THREADS_VAR):
        env[BLAS_THREADS_VAR] = DEFAULT_BLAS_THREADS


def suite_environment(base: Mapping[str, str] | None = None) -> dict[str, str]:
    """Return a copy of ``base`` (default: ``os.environ``) with the suite's defaults set.

    Values the user set are kept; only unset or empty variables get defaults.
    """
    env = dict(os.environ if base is None else base)
    _fill_defaults(env)
    return env


def apply_suite_defaults() -> None:
    """Set the suite's defaults in this process's environment (before ``rclpy.init``)."""
    _fill_defaults(os.environ)
