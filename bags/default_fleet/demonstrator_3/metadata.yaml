rosbag2_bagfile_information:
  version: 9
  storage_identifier: mcap
  relative_file_paths:
  - demonstrator_3.mcap
  duration:
    nanoseconds: 39992000000
  starting_time:
    nanoseconds_since_epoch: 1000000000
  message_count: 10000
  topics_with_message_count:
  - topic_metadata:
      name: /demo/sample
      type: hetero_il_msgs/msg/DemoSample
      serialization_format: cdr
      offered_qos_profiles: []
      type_description_hash: RIHS01_7c59366b0191513ddef0dfe691efdafd1048239f42c1b36c90be327648b8490d
    message_count: 5000
  - topic_metadata:
      name: /eval/optimality
      type: hetero_il_msgs/msg/OptimalityLabel
      serialization_format: cdr
      offered_qos_profiles: []
      type_description_hash: RIHS01_6ef2d426ffedae944cb8b51dfc73721c27f84b27cd16f5301ec54361fd9bfa99
    message_count: 5000
  compression_format: ''
  compression_mode: ''
  files:
  - path: demonstrator_3.mcap
    starting_time:
      nanoseconds_since_epoch: 1000000000
    duration:
      nanoseconds: 39992000000
    message_count: 10000
  custom_data: {}
  ros_distro: jazzy
