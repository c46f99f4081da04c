rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    posegraph_ros.source: test3_2015_ros2_mcap (first 10 s)
  duration:
    nanoseconds: 9997342074
  files:
  - duration:
      nanoseconds: 9997342074
    message_count: 1991
    path: ardrone.mcap
    starting_time:
      nanoseconds_since_epoch: 1381518692965682410
  message_count: 1991
  relative_file_paths:
  - ardrone.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1381518692965682410
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 1991
    topic_metadata:
      name: /ardrone/odometry/raw
      offered_qos_profiles: []
      serialization_format: cdr
      type: nav_msgs/msg/Odometry
      type_description_hash: 
        RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0
  version: 9
