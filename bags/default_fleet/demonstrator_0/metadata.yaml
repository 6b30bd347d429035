rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data: null
  duration:
    nanoseconds: 39992000000
  files:
  - duration:
      nanoseconds: 39992000000
    message_count: 10000
    path: demonstrator_0.mcap
    starting_time:
      nanoseconds_since_epoch: 1000000000
  message_count: 10000
  relative_file_paths:
  - demonstrator_0.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1000000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 5000
    topic_metadata:
      name: /demo/sample
      offered_qos_profiles: []
      serialization_format: cdr
      type: hetero_il_msgs/msg/DemoSample
      type_description_hash: 
        RIHS01_7c59366b0191513ddef0dfe691efdafd1048239f42c1b36c90be327648b8490d
  - message_count: 5000
    topic_metadata:
      name: /eval/optimality
      offered_qos_profiles: []
      serialization_format: cdr
      type: hetero_il_msgs/msg/OptimalityLabel
      type_description_hash: 
        RIHS01_6ef2d426ffedae944cb8b51dfc73721c27f84b27cd16f5301ec54361fd9bfa99
  version: 9
