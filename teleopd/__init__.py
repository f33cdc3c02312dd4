"""
teleopd: master-slave teleoperation daemon with force feedback.

A KUKA iiwa master is hand-guided by an operator; a Schunk Powerball slave mirrors it, and the
slave's wrist force-torque sensor comes back to the operator as virtual springs.
"""

__version__ = "0.1.0"
