"""The console scripts of couch_bridge: each imports its module only when run, quiet if
stopped while that import runs (``couch_interfaces.entry``)."""

from __future__ import annotations

from couch_interfaces.entry import entry_point

couch_bridge = entry_point('couch_bridge.bridge_node', 'couch_bridge')
