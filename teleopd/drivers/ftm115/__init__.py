"""drivers.ftm115."""
