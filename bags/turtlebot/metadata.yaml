rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    posegraph_ros.source: nav2_turtlebot_rosbag2 (+ loop closures from 
      /amcl_pose revisits)
  duration:
    nanoseconds: 101394000000
  files:
  - duration:
      nanoseconds: 101394000000
    message_count: 2962
    path: turtlebot.mcap
    starting_time:
      nanoseconds_since_epoch: 924102000000
  message_count: 2962
  relative_file_paths:
  - turtlebot.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 924102000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 2639
    topic_metadata:
      name: /odom
      offered_qos_profiles: []
      serialization_format: cdr
      type: nav_msgs/msg/Odometry
      type_description_hash: 
        RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0
  - message_count: 135
    topic_metadata:
      name: /amcl_pose
      offered_qos_profiles: []
      serialization_format: cdr
      type: geometry_msgs/msg/PoseWithCovarianceStamped
      type_description_hash: 
        RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e
  - message_count: 53
    topic_metadata:
      name: /loop_closures
      offered_qos_profiles: []
      serialization_format: cdr
      type: nav_msgs/msg/Odometry
      type_description_hash: 
        RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0
  - message_count: 135
    topic_metadata:
      name: /ground_truth
      offered_qos_profiles: []
      serialization_format: cdr
      type: nav_msgs/msg/Odometry
      type_description_hash: 
        RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0
  version: 9
