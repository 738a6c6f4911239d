"""Serial protocol, driver, mock device and bridge node for couch hardware."""
