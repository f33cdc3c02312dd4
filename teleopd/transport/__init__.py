"""Cross-process transports: the zenoh session and the CAN socket interface of the simulated rig."""
