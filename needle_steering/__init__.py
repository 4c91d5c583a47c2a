"""Bevel-tip needle steering to multiple targets: planning, closed-loop simulation, ROS 2 nodes."""

__version__ = '0.1.0'
