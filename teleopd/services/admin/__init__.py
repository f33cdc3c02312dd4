"""services.admin."""
