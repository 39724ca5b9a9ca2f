"""Real devices: Allegro V4 CAN driver, Wonik ROS 2 adapter, Vicon adapters, and their test doubles."""
