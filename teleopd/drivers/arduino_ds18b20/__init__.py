"""drivers.arduino_ds18b20."""
