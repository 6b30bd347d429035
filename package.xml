<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>hetero_il_ros</name>
  <version>0.1.0</version>
  <description>
    Imitation learning from heterogeneous demonstrators with unknown expertise: ROS 2 nodes that
    ingest a fleet's recordings, estimate each operator's expertise and a per-sample optimality
    score (EM over a surrogate demonstrator classifier), serve expert alignment queries, and train
    a SAC policy in MuJoCo on the learned reward.
  </description>
  <maintainer email="dev@hetero-il-ros.local">hetero_il_ros developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>hetero_il_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- Not packaged by rosdep: install with pip from requirements.txt (torch, mujoco, gymnasium,
       stable-baselines3, rosbags, mcap, safetensors). -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
