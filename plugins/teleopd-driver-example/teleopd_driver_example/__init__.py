"""Example out-of-tree teleopd driver distribution (found only through its entry point)."""
