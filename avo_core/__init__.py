"""avo_core: models, constraints, CSVTO solver, value functions, data and evaluation.

Pure Python + torch + numpy. Never imports rclpy, pybullet or the ROS packages.
"""

__version__ = "0.1.0"
