"""The science, free of ROS: numpy and torch only, so it can be tested and benchmarked alone."""
