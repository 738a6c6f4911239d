"""The simulated treatment room, and the one composition root of the suite.

- ``plant``: the simulated couch with its internal controller at 1 kHz (core, compiled
  kernels, mechanics per couch kind, trajectory generator, PID), its nodes and its
  identification (chirp, fit).
- ``device``: the mock serial device, the plant behind couch_bridge's protocol.
- ``bags``: recording, replay, respiratory-trace formats and import, bag reports.
- ``room``: the room launcher, the simulated imaging system, the demo and the fuzzer.
- ``evaluation``: offline tumour tracking (``couch_track``), the controller's tracking core
  on the plant.

The deployable packages (couch_interfaces, couch_kinematics, couch_controller,
couch_bridge) never import this one; it composes them.
"""
