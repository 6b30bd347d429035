"""Reading and writing demonstration recordings (rosbag2: MCAP or sqlite3). No rclpy import."""
