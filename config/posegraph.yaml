# Defaults of every posegraph_node parameter (ROS 2 parameter file).
# Load with: posegraph-node --ros-args --params-file config/posegraph.yaml
# Floats are written as floats: rclpy fixes each parameter's type from its default.
posegraph_node:
  ros__parameters:
    # odometry input topic (nav_msgs/Odometry)
    odom_topic: "odom"
    # loop-closure input topic (posegraph_msgs/LoopClosure)
    loop_closure_topic: "loop_closures"
    # loop-closure input topic in the nav_msgs/Odometry convention of doc/node.md
    loop_closure_odom_topic: "loop_closures_odom"
    # absolute pose input topic (geometry_msgs/PoseWithCovarianceStamped, map frame)
    pose_prior_topic: "pose_priors"
    # history depth of the odometry subscription (a burst beyond it is lost)
    odom_qos_depth: 1000
    # history depth of the loop-closure and pose-prior subscriptions
    loop_closure_qos_depth: 1000
    # reliability of the odometry subscription [reliable, best_effort]
    odom_qos_reliability: "reliable"
    # global frame of the Path and priors
    map_frame: "map"
    # odometry frame (child of map_frame)
    odom_frame: "odom"
    # robot body frame, the odometry's child_frame_id; '' = the first odometry message's
    base_frame: "base_link"
    # static frames pose priors may be stated in besides map_frame: entries 'FRAME X Y YAW', the pose of FRAME in map_frame (m, m, rad).
    # Unset ([]) = priors only in map_frame; an empty list cannot be written in a ROS parameter file. Example:
    # prior_frames: ["gps 0.0 0.0 0.0"]
    # publish map->odom on /tf when tf2_msgs is available
    publish_tf: true
    # period of the map->odom timer on /tf, on the node clock (s); 0 = /tf only after updates, stamped with the newest odometry
    transform_publish_period: 0.05
    # the map->odom timer stamps each transform this far after now (future-dated, so lookups at fresh sensor stamps do not extrapolate) (s)
    transform_timeout: 0.1
    # sensor_msgs/NavSatFix input topic, fixes become x/y priors in a local ENU map_frame (x east, y north); '' = off
    gps_topic: ""
    # map origin [latitude_deg, longitude_deg, altitude_m] (WGS-84); unset ([]) = the first accepted fix.
    # An empty list cannot be written in a ROS parameter file (its type is unknown): set it, e.g.
    # gps_datum: [47.3769, 8.5417, 408.0]
    # GNSS antenna position [x, y] in base_frame (m); the prior is on the base
    gps_lever_arm_xy: [0.0, 0.0]
    # x/y sigma of a fix with position_covariance_type UNKNOWN or an unusable covariance (m)
    gps_default_sigma_m: 5.0
    # drop a fix whose largest horizontal sigma exceeds this (m); 0 = keep every fix
    gps_max_sigma_m: 0.0
    # drop a pose whose roll or pitch exceeds this (rad): the robot is not planar
    max_tilt_rad: 0.3
    # a quaternion with | |q| - 1 | up to this is normalized, beyond it dropped
    quaternion_norm_tolerance: 0.01
    # new keyframe when translation since the last one reaches this (m)
    min_translation_m: 0.2
    # new keyframe when rotation since the last one reaches this (rad)
    min_rotation_rad: 0.2
    # new keyframe when this much time passed since the last one (s); 0 = off
    max_interval_sec: 0.0
    # odometry factor covariance: fixed sigmas, motion-scaled sigmas, or the message's [fixed, motion_scaled, message]
    covariance_mode: "motion_scaled"
    # fixed mode: forward sigma per keyframe step (m)
    fixed_sigma_x_m: 0.05
    # fixed mode: lateral sigma per keyframe step (m)
    fixed_sigma_y_m: 0.05
    # fixed mode: yaw sigma per keyframe step (rad)
    fixed_sigma_yaw_rad: 0.02
    # motion_scaled: translation sigma of a step without motion (m)
    motion_sigma_xy_floor_m: 0.005
    # motion_scaled: yaw sigma of a step without motion (rad)
    motion_sigma_yaw_floor_rad: 0.002
    # motion_scaled: translation sigma per metre travelled (m/m)
    motion_sigma_xy_per_m: 0.05
    # motion_scaled: translation sigma per radian turned (m/rad)
    motion_sigma_xy_per_rad: 0.01
    # motion_scaled: yaw sigma per metre travelled (rad/m)
    motion_sigma_yaw_per_m: 0.01
    # motion_scaled: yaw sigma per radian turned (rad/rad)
    motion_sigma_yaw_per_rad: 0.05
    # floor applied to the eigenvalues of message covariances (units^2)
    min_covariance_eigenvalue: 1.0e-12
    # loop closure x sigma when the message has none (m, frame i)
    loop_sigma_x_m: 0.1
    # loop closure y sigma when the message has none (m, frame i)
    loop_sigma_y_m: 0.1
    # loop closure yaw sigma when the message has none (rad)
    loop_sigma_yaw_rad: 0.05
    # pose prior x/y sigma when the message has none (m, map frame)
    prior_sigma_xy_m: 0.5
    # pose prior yaw sigma when the message has none (rad)
    prior_sigma_yaw_rad: 0.1
    # sigma of the prior fixing the first keyframe at its odometry pose (m)
    first_pose_prior_sigma_xy_m: 0.001
    # yaw sigma of the prior on the first keyframe (rad)
    first_pose_prior_sigma_yaw_rad: 0.001
    # a stamp this close to a keyframe uses that keyframe (s)
    stamp_tolerance_sec: 0.01
    # odometry messages kept for interpolation (count)
    odom_buffer_size: 20000
    # odometry kept for interpolation (s of stamps); 0 = count only
    odom_buffer_sec: 300.0
    # closures and priors waiting for odometry (count)
    loop_queue_size: 100
    # a waiting closure is dropped after this much stamp time (s)
    loop_queue_timeout_sec: 5.0
    # rejected closures kept for markers and diagnostics (count)
    rejected_history_size: 1000
    # reject a new closure whose Mahalanobis chi2 against the current estimate, with the joint pose uncertainty, exceeds this (3 dof: 16.27 keeps 99.9% of true ones); 0 = off
    loop_chi2_gate: 0.0
    # solve right away when a loop closure is accepted
    optimize_on_loop_closure: true
    # period of the optimize timer (s)
    optimize_period_sec: 1.0
    # solver iteration cap per solve
    max_iterations: 50
    # wall-time budget of one solve, checked between iterations; the next solve goes on from where it stopped (s); 0 = none (a budget that triggers makes replays timing-dependent)
    max_solve_time_sec: 0.0
    # solver stops when a step lowers chi2 by less than this fraction (tight: the online estimate equals the batch optimum)
    solver_rel_chi2_tol: 1.0e-10
    # solver stops when the step norm is below this
    solver_step_tol: 1.0e-9
    # timer and loop-closure solves: incremental (a Bayes tree: only the cliques of what changed are re-eliminated, only what went nonlinear is relinearized; each estimate within 0.1% chi2 of the optimum) or batch (the whole graph every time); ~/optimize and a replay's final solve are batch either way [incremental, batch]
    solver_mode: "incremental"
    # after each solve, ~/pose covariance from the marginal of the newest keyframe (three triangular solves with the solve's factorization); false: odometry-propagated covariance only
    compute_pose_covariance: true
    # robust kernel on loop closures [none, huber, cauchy, dcs]
    robust_kernel: "none"
    # robust kernel width in sqrt(chi2) units (DCS: Phi)
    robust_scale: 1.0
    # a backwards clock or odometry-stamp jump larger than this is a jump (s)
    clock_jump_threshold_sec: 1.0
    # what a backwards clock jump does [reset, ignore]
    clock_jump_action: "reset"
    # odometry silent longer than this (s) is a gap: the motion across it gets a weak factor (odom_gap_sigma_*); 0 = off
    max_odom_gap_sec: 2.0
    # x/y sigma added to the odometry factor across a gap (m)
    odom_gap_sigma_xy_m: 10.0
    # yaw sigma added to the odometry factor across a gap (rad)
    odom_gap_sigma_yaw_rad: 1.0
    # ~/save_graph and autosave write <save_path> (.g2o) + .json
    save_path: ""
    # resume from this saved graph at start-up; empty = start fresh
    load_path: ""
    # autosave to save_path every this many seconds; 0 = off
    autosave_period_sec: 0.0
    # in localization mode, live keyframes kept beyond the fixed map; older ones are dropped into a prior on the window start (count)
    localization_window_keyframes: 50
    # at most one warning per reason per this many seconds
    log_throttle_sec: 5.0
    # the node sets Python's thread switch interval to this at start-up, so odometry callbacks get the interpreter back quickly while a solve runs (s); 0 = leave Python's
    gil_switch_interval_sec: 0.0005
    # configure and activate at start-up; false = stay unconfigured until ~/change_state (a launch file or lifecycle manager drives the transitions)
    autostart: true
