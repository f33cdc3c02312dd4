"""drivers.zenoh_master."""
