"""pipeline.ft."""
