"""The mock serial device: the plant behind couch_bridge's protocol (``engine``, without I/O)
and ``couch_mock_device`` behind a real pseudo-terminal."""
