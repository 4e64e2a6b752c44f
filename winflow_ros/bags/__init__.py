"""rosbag2 files without ROS: the crash-safe writer the recorder uses and the repair (reindex) of an unclosed bag."""
