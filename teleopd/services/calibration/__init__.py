"""services.calibration."""
