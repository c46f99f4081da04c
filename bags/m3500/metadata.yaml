rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    posegraph_ros.source: m3500.g2o
  duration:
    nanoseconds: 349901000000
  files:
  - duration:
      nanoseconds: 349901000000
    message_count: 5454
    path: m3500.mcap
    starting_time:
      nanoseconds_since_epoch: 1700000000000000000
  message_count: 5454
  relative_file_paths:
  - m3500.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1700000000000000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 3500
    topic_metadata:
      name: /odom
      offered_qos_profiles: []
      serialization_format: cdr
      type: nav_msgs/msg/Odometry
      type_description_hash: 
        RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0
  - message_count: 1954
    topic_metadata:
      name: /loop_closures
      offered_qos_profiles: []
      serialization_format: cdr
      type: nav_msgs/msg/Odometry
      type_description_hash: 
        RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0
  version: 9
