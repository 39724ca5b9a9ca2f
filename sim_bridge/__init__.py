"""pybullet simulation of the Allegro hand and screwdriver, and its ROS node."""
