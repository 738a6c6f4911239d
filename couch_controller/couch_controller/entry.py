"""The console scripts of couch_controller: each imports its module only when run, quiet if
stopped while that import runs (``couch_interfaces.entry``)."""

from __future__ import annotations

from couch_interfaces.entry import entry_point

couch_send_setpoint = entry_point('couch_controller.send_setpoint', 'couch_send_setpoint')
couch_controller = entry_point('couch_controller.controller_node', 'couch_controller')
couch_send_correction = entry_point('couch_controller.send_correction', 'couch_send_correction')
couch_state_relay = entry_point('couch_controller.state_relay', 'couch_state_relay')
