"""The ROS 2 nodes of the controller: thin shells that declare parameters, move messages and call a core."""
