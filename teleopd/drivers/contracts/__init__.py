"""drivers.contracts."""
