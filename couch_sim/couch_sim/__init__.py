"""The simulated couch: plant, trace replay, recording and the treatment-room demo."""
