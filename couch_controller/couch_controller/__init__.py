"""Nodes that decide where the couch goes and when it may move."""
