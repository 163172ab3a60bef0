# controller_node parameters (ROS 2 params file:
#   controller_node --ros-args --params-file config/controller.yaml [-p use_sim_time:=true]).
# Every number of the whole-body controller is here; the values are the paper's (App. D.3).
# The same names are the fields of mof_core.control.config.ControllerConfig (a test checks that
# this file names every field and matches its defaults). Floats must be written as floats.
controller_node:
  ros__parameters:
    # Control rate (Hz): state estimation and IK run at 100 Hz on the real robot.
    rate_hz: 100.0
    # MJCF of the robot; "" = mof_core.robot_model.resolve_model_path's default order.
    model_path: ""
    # Publish /wbc/status every n cycles (1: at the control rate).
    status_every_n_cycles: 1
    # SCHED_FIFO priority (1-99) of the control thread where the process may use it (CAP_SYS_NICE
    # or an rtprio limit), as a robot's control process runs; 0: normal scheduling. Refused: logged.
    realtime_priority: 0
    scheduler:
      # Hold when the newest chunk is older than this (s); a chunk this old on arrival is refused.
      chunk_timeout_s: 5.0
      # A chunk stamped further than this ahead of the controller's clock is refused (s). The same
      # tolerance applies to every sensor stamp: one clock offset, treated alike on every input.
      future_tolerance_s: 0.5
      # Largest accepted spacing of the actions of a chunk (s); the policy sends 0.2.
      max_action_dt_s: 1.0
      # Largest accepted horizon (the policy sends 16 in sim, 32 on the real robot).
      max_horizon: 1024
      # Gripper commands within [-tol, 1 + tol] are clipped to [0, 1]; further out, refused.
      gripper_tolerance: 0.25
      # Targets further than this from the base (m) are refused: garbage, not a reach.
      max_target_distance_m: 3.0
      # Rotation columns whose angle's sine |c1 x c2|/(|c1||c2|) is below this are refused: Gram-Schmidt
      # would turn their tiny difference into a full axis (an error d turns the frame by ~d/sine).
      min_rotation_column_sine: 0.01
    inputs:
      # Hold when the newest joint state / odometry / wrench is older than this (s).
      joint_state_timeout_s: 0.1
      odom_timeout_s: 0.1
      wrench_timeout_s: 0.1
      # Without fresh wrist wrenches neither the guard nor the admittance works: hold.
      require_wrench: true
      # Odometry kept to anchor a chunk at its stamp (s), and how far outside it a stamp may lie.
      odom_history_s: 10.0
      odom_lookup_tolerance_s: 0.05
      # A chunk stamped before that history, with nothing commanded yet since the start or a reset,
      # is anchored at the earliest reading if the base stood still within these (m, rad) since.
      odom_at_rest_position_m: 0.002
      odom_at_rest_angle_rad: 0.005
      # A joint measured further than this outside its limits is not trusted (rad).
      joint_limit_tolerance_rad: 0.05
      # Odometry jump: between readings dt apart the base may move at most
      # odom_max_speed_m_s*dt + odom_jump_margin_m and turn odom_max_yaw_rate_rad_s*dt +
      # odom_jump_margin_rad (dt capped at odom_timeout_s). The wheels' top speed is 0.31 m/s and
      # 1.18 rad/s; beyond the bound the odometry frame moved (relocalization, driver restart):
      # the targets anchored in it are dropped and the robot holds until a newer chunk.
      odom_max_speed_m_s: 0.5
      odom_max_yaw_rate_rad_s: 2.0
      odom_jump_margin_m: 0.02
      odom_jump_margin_rad: 0.05
      # Carry joint states and odometry forward from their stamps to the cycle's time with the
      # controller's own commands since (a Smith predictor; mof_core/control/latency.py).
      latency_compensation: true
      # Command transport latency (s): commands sent this long before a reading's stamp are
      # not in it yet either.
      command_latency_s: 0.0
    filter:
      # First-order low-pass on the interpolated targets (Hz).
      cutoff_hz: 1.0
    admittance:
      # The paper's real-robot setting. The simulator overrides it with config/controller_sim.yaml
      # (the reason is there and in docs/controller.md).
      enabled: true
      # The direct force-control term acts on translation only; its gains are zero.
      mode: translation_force
      desired_wrench: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
      stiffness_translational: [300.0, 300.0, 300.0]
      stiffness_rotational: [1.0, 1.0, 1.0]
      damping_translational: [7.0, 7.0, 7.0]
      damping_rotational: [0.2, 0.2, 0.2]
      force_gain: [0.0, 0.0, 0.0]
      # Largest offset the admittance may add to a target (m, rad).
      max_offset_translation_m: 0.1
      max_offset_rotation_rad: 0.5
      # Low-pass on the wrench the admittance reads (Hz; 0.0 = raw). The guard reads raw wrenches.
      wrench_filter_hz: 0.0
    ik:
      # Task costs (pin-pink convention: they multiply the residual).
      position_weight: 10000.0
      orientation_weight: 10000.0
      torso_posture_weight: 200.0
      arm_posture_weight: 0.0
      joint_regularization_weight: 10.0
      # The paper's base weights, on the base's displacement per control period in its
      # velocity-space objective: the displacement QP applies them x dt (docs/controller.md).
      base_translation_weight: 5000.0
      base_rotation_weight: 5000.0
      # Tikhonov damping of the QP.
      damping: 1.0e-06
      # Task gains in (0, 1] (1: close the error in one cycle, pink's default). The IK closes its
      # loop on the measured joints through the servos' lag: dead-beat gains oscillate on the
      # simulated RB-Y1; these track moving targets to a few mm there (docs/controller.md).
      ee_gain: 0.15
      posture_gain: 0.02
      # Feed the commanded targets' motion forward (no lag on moving targets).
      feedforward: true
      # false: hold the base (fixed-base tasks such as lift_tray); only the upper body moves.
      base_enabled: true
      # Nominal torso posture (torso_0..5) and arm posture (right_arm_0..6, left_arm_0..6), rad:
      # left out here so they follow mof_core.robot_model.HOME_POSITIONS (the pose the sim tasks
      # start from); set ik.torso_nominal / ik.arm_nominal (6 / 14 floats) to override.
      # Torso-base displacement bound: |x|, |y| of torso_frame's origin in the base frame (m).
      torso_base_limit_x_m: 0.15
      torso_base_limit_y_m: 0.15
      torso_frame: link_torso_5
      # Joint position limits as pink's ConfigurationLimit gain.
      position_limit_gain: 0.5
      # Scales robot_model.JOINT_VELOCITY_LIMITS (joints and wheels), <= 1.
      velocity_limit_scale: 1.0
      qp_iteration_limit: 1000
      qp_primal_tolerance: 1.0e-06
      # Acceleration bounds around the previous command, |u - u_prev| <= a_max*dt (not in the
      # paper): without them a target stepping 5 cm jumped a joint 0 -> 1.5 rad/s in one cycle.
      # Arms 10 rad/s^2 (below common 7-DoF arms' datasheet values), torso 5 (it carries both
      # arms), base 1 m/s^2 and 2 rad/s^2 (top speed in 0.3-0.6 s). Joint position limits win
      # where they brake harder; a hold still commands zero at once.
      arm_acceleration_limit: 10.0
      torso_acceleration_limit: 5.0
      base_linear_acceleration_limit: 1.0
      base_yaw_acceleration_limit: 2.0
    guard:
      # Latch when |force| or |torque| on either wrist exceeds these (N, N*m).
      force_limit_n: 120.0
      torque_limit_nm: 12.0
    head:
      # Point the head at the look-at point of 23-D chunks (pan/tilt gain, 1/s).
      look_at_enabled: true
      gain: 2.0
