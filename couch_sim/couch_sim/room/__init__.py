"""The simulated treatment room: the launcher (``couch_room``), the imaging system, the demo
scenario and ``couch_demo``, the fuzzer, the room configuration and launch file."""
