"""The console scripts of couch_sim: each imports its module only when run, quiet if
stopped while that import runs (``couch_interfaces.entry``)."""

from __future__ import annotations

from couch_interfaces.entry import entry_point

couch_ideal_plant = entry_point('couch_sim.plant.ideal_node', 'couch_ideal_plant')
couch_demo = entry_point('couch_sim.room.demo', 'couch_demo')
couch_plant = entry_point('couch_sim.plant.node', 'couch_plant')
couch_chirp = entry_point('couch_sim.plant.chirp_cli', 'couch_chirp')
couch_fit_plant = entry_point('couch_sim.plant.fit', 'couch_fit_plant')
couch_record = entry_point('couch_sim.bags.record', 'couch_record')
couch_replay = entry_point('couch_sim.bags.replay', 'couch_replay')
couch_trace_to_bag = entry_point('couch_sim.bags.trace_to_bag', 'couch_trace_to_bag')
couch_bag_report = entry_point('couch_sim.bags.report', 'couch_bag_report')
couch_imaging = entry_point('couch_sim.room.imaging', 'couch_imaging')
couch_room = entry_point('couch_sim.room.launcher', 'couch_room')
couch_fuzz = entry_point('couch_sim.room.fuzz', 'couch_fuzz')
couch_mock_device = entry_point('couch_sim.device.mock_device', 'couch_mock_device')
couch_track = entry_point('couch_sim.evaluation.track_cli', 'couch_track')
couch_study = entry_point('couch_sim.evaluation.study_cli', 'couch_study')
