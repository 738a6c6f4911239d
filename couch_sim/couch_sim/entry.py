"""The console scripts of couch_sim: each imports its module only when run, quiet if
stopped while that import runs (``couch_interfaces.entry``)."""

from __future__ import annotations

from couch_interfaces.entry import entry_point

couch_ideal_plant = entry_point('couch_sim.ideal_plant_node', 'couch_ideal_plant')
couch_demo = entry_point('couch_sim.demo', 'couch_demo')
couch_plant = entry_point('couch_sim.plant_node', 'couch_plant')
couch_chirp = entry_point('couch_sim.chirp_cli', 'couch_chirp')
couch_fit_plant = entry_point('couch_sim.fit_plant', 'couch_fit_plant')
couch_record = entry_point('couch_sim.recorder_node', 'couch_record')
couch_replay = entry_point('couch_sim.replay_node', 'couch_replay')
couch_trace_to_bag = entry_point('couch_sim.trace_to_bag', 'couch_trace_to_bag')
couch_bag_report = entry_point('couch_sim.bag_report', 'couch_bag_report')
couch_imaging = entry_point('couch_sim.imaging_node', 'couch_imaging')
couch_room = entry_point('couch_sim.room', 'couch_room')
couch_fuzz = entry_point('couch_sim.fuzz', 'couch_fuzz')
