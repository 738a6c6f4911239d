"""Console entry points that end quietly when stopped while they start.

An executable of the suite imports rclpy, numpy, scipy and (for the plant) numba before its
``main`` runs: a second of CPU when idle, several on a busy machine. A Ctrl-C or SIGTERM
in that time would end in a ``KeyboardInterrupt`` traceback from deep inside an import (or
a kill by SIGTERM's default action). The console scripts therefore call a function made by
``entry_point``, which imports the executable's module under a handler of its own: a stop
signal while importing ends the process at once with one line and exit 0, as a stop of a
running node does. The handler ends the process with ``os._exit``: nothing has been
opened or started yet, and an exception raised into an import would be turned into an
``ImportError`` by the extension module being loaded (numpy's does). From ``main`` on,
the executable handles its signals itself (``node_support.run_node`` for the nodes).

This module imports only the standard library (and ``couch_interfaces.environment``, which
is plain Python), so that the handler is in place before anything heavy loads, and so that
the BLAS thread default (see ``environment``) is set before numpy loads.
"""

from __future__ import annotations

import importlib
import os
import signal
import sys
from collections.abc import Callable
from types import FrameType

from couch_interfaces.environment import set_blas_default


class EntryPoint:
    """The console-script function of ``executable``, whose ``main`` is in ``module``."""

    def __init__(self, module: str, executable: str) -> None:
        self.module, self.executable = module, executable

    def _stop(self, _signum: int, _frame: FrameType | None) -> None:
        os.write(sys.stderr.fileno(), f'{self.executable}: stopped while starting\n'.encode())
        os._exit(0)

    def __call__(self) -> int:
        """Import the module (a stop signal meanwhile ends the process, exit 0), then run
        its ``main``."""
        previous = {sig: signal.signal(sig, self._stop) for sig in (signal.SIGINT, signal.SIGTERM)}
        set_blas_default(os.environ)
        try:
            main: Callable[[], int | None] = importlib.import_module(self.module).main
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        return main() or 0


def entry_point(module: str, executable: str) -> EntryPoint:
    """The console-script function of ``executable``, whose ``main`` is in ``module``."""
    return EntryPoint(module, executable)
