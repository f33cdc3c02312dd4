"""pipeline.kinematics."""
