"""Errors of the simulated room: one root, ``SimError``.

Each is also the built-in error it has always been (a ``ValueError`` for a refused value, a
``RuntimeError`` for a bag that cannot be written or read), so that callers catching those
keep working, and a caller of the simulator can catch everything it raises with one
``except SimError``.
"""

from __future__ import annotations

from pathlib import Path


class SimError(Exception):
    """Any error of couch_sim."""


class PlantError(SimError, ValueError):
    """A plant parameter, command or state that the plant refuses."""


class ParameterError(PlantError):
    """A missing, malformed or out-of-range plant parameter."""


class CommandError(PlantError):
    """A reference or setpoint that the plant refuses (non-finite, out of range, wrong size)."""


class PlantFault(PlantError):
    """The simulation left its valid range (kinematics diverged); the plant stops."""


class EvaluationError(SimError, ValueError):
    """A setting the offline evaluation cannot run with (latency, imaging rate)."""


class StudyError(SimError, ValueError):
    """A study file, or a study run, that cannot be carried out; the message names the study
    file and the key (``settings.pattern.latency_s``) or the trace."""


class BagError(SimError, RuntimeError):
    """A bag that cannot be written or read; the message names the bag, topic and reason."""


class BagWriteError(BagError):
    """A write to a bag that failed: the storage file, metadata or scratch folder at ``path``
    could not be written, opened, closed, moved or removed, for ``reason`` (the operating
    system's error as a rule: no space left on the device, an I/O error, a folder removed).

    A recorder stops on it: the messages not yet in a closed file of the bag are lost, and it
    says so, rather than going on and dropping more of them unnoticed.
    """

    def __init__(self, path: str | Path, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f'{self.path}: {reason}')

    def __reduce__(self) -> tuple[type[BagWriteError], tuple[str, str]]:
        return type(self), (self.path, self.reason)


class TraceFormatError(SimError, ValueError):
    """A trace file that cannot be read; the message names the file and line."""

    def __init__(self, path: str | Path, line: int | None, reason: str) -> None:
        self.path = str(path)
        self.line = line
        self.reason = reason
        where = f'{self.path}:{line}' if line is not None else self.path
        super().__init__(f'{where}: {reason}')

    def __reduce__(self) -> tuple[type[TraceFormatError], tuple[str, int | None, str]]:
        # Picklable across a multiprocessing pool (the benchmarks use one).
        return type(self), (self.path, self.line, self.reason)
