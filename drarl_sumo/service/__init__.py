"""Case store, zenoh bus (key expressions, config), ingest/reasoner/trainer services."""
