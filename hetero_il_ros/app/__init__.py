"""The application layer without ROS: what nodes, CLI and pipeline share (contracts, settings, sessions)."""
