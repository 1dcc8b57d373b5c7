"""resEMS datastore service."""
