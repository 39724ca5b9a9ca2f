"""rclpy plumbing shared by the ROS-side packages (avo_ros, sim_bridge, hardware_bridge).

Each of those depends on avo_core and on this package, never on one another. Here: the QoS
profiles of the graph, :class:`GraphNode` (the base of its nodes), :func:`run_node` (the ``main``
of every node process), :func:`exit_process`, message stamps from seconds, and
(``avo_rclpy.watchdog``) the exit watchdog of the nodes' and the command-line tools' clean-up.
"""

from avo_rclpy.node import GraphNode, exit_process, run_node
from avo_rclpy.qos import latched_qos, qos, reliable_qos, sensor_qos
from avo_rclpy.stamps import to_time

__all__ = [
    "GraphNode",
    "exit_process",
    "latched_qos",
    "qos",
    "reliable_qos",
    "run_node",
    "sensor_qos",
    "to_time",
]
