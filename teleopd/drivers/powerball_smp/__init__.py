"""drivers.powerball_smp."""
