rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    posegraph_ros.false_loop_closures: '[[1700000000900000000, 1700000004100000000],
      [1700000001800000000, 1700000005000000000], [1700000001700000000, 1700000005900000000],
      [1700000001500000000, 1700000006500000000], [1700000006300000000, 1700000009200000000],
      [1700000011100000000, 1700000018800000000], [1700000016000000000, 1700000021500000000],
      [1700000008200000000, 1700000026300000000], [1700000022700000000, 1700000026500000000],
      [1700000012800000000, 1700000028900000000], [1700000019200000000, 1700000029700000000],
      [1700000012600000000, 1700000029900000000], [1700000015500000000, 1700000031200000000],
      [1700000023400000000, 1700000040700000000]]'
    posegraph_ros.simulation: '{"num_poses": 500, "seed": 0, "world_size": 0, "step_m":
      1.0, "turn_probability": 0.3, "odom_sigma_xyt": [0.05, 0.05, 0.01], "loop_sigma_xyt":
      [0.05, 0.05, 0.01], "loop_probability": 0.5, "max_loops_per_pose": 1, "min_loop_gap":
      20, "false_fraction": 0.1, "rate_hz": 10.0, "start_stamp_ns": 1700000000000000000}'
    posegraph_ros.source: posegraph_ros.simulate.simulate_manhattan
  duration:
    nanoseconds: 49900000000
  files:
  - duration:
      nanoseconds: 49900000000
    message_count: 1152
    path: simulated.mcap
    starting_time:
      nanoseconds_since_epoch: 1700000000000000000
  message_count: 1152
  relative_file_paths:
  - simulated.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1700000000000000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 500
    topic_metadata:
      name: /odom
      offered_qos_profiles: []
      serialization_format: cdr
      type: nav_msgs/msg/Odometry
      type_description_hash: 
        RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0
  - message_count: 152
    topic_metadata:
      name: /loop_closures
      offered_qos_profiles: []
      serialization_format: cdr
      type: nav_msgs/msg/Odometry
      type_description_hash: 
        RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0
  - message_count: 500
    topic_metadata:
      name: /ground_truth
      offered_qos_profiles: []
      serialization_format: cdr
      type: nav_msgs/msg/Odometry
      type_description_hash: 
        RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0
  version: 9
