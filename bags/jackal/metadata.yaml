rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    posegraph_ros.source: test2_ros2_mcap (/jackal_velocity_controller/odom)
  duration:
    nanoseconds: 61180000000
  files:
  - duration:
      nanoseconds: 61180000000
    message_count: 3060
    path: jackal.mcap
    starting_time:
      nanoseconds_since_epoch: 47584000000
  message_count: 3060
  relative_file_paths:
  - jackal.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 47584000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 3060
    topic_metadata:
      name: /jackal_velocity_controller/odom
      offered_qos_profiles: []
      serialization_format: cdr
      type: nav_msgs/msg/Odometry
      type_description_hash: 
        RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0
  version: 9
