"""Bags and traces: the rosbag2 writer and replay source (``storage``), the recorder and replay
nodes, respiratory-trace formats, trace import and bag reports."""
