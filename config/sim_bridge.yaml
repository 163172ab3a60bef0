# sim_bridge_node parameters (`sim_bridge_node --ros-args --params-file config/sim_bridge.yaml`).
sim_bridge_node:
  ros__parameters:
    # Task: lift_tray (fixed base), serving, pouring.
    task: lift_tray
    # Seed of the episode at start-up and on /sim/reset_episode; -1: the next seed of the
    # held-out evaluation range (1000000, 1000001, ...).
    seed: -1
    # RB-Y1 MJCF file or MuJoCo Menagerie root; empty: $MOF_RBY1_MODEL, $MENAGERIE_ROOT, or
    # the model shipped in mof_core/assets/rby1a/mujoco/flat_act_v1.2.xml.
    model_path: ""
    # true: no cameras (nothing rendered, no image topics).
    low_dim: false
    cameras: [head, left_wrist, right_wrist]
    image_height: 84
    image_width: 84
    # Hz of simulation time; images are rendered only at this rate.
    camera_rate: 10.0
    # Hz (wall): /clock, /joint_states, /odom and the wrenches.
    state_rate: 100.0
    # Simulation seconds per wall second the node aims for.
    real_time_factor: 1.0
    # Most simulation time (s) one tick may catch up; beyond it the simulation slows down.
    max_catch_up: 0.05
    # true: every tick advances one state period, and once the controller follows /clock, waits
    # for its command stamped at the time just published, so each command acts over its own
    # control period whatever the load (the simulation slows down instead; sim_bridge/node.py).
    lockstep: true
    # Seconds (wall) a lockstep tick waits for the controller's command before stepping without it.
    lockstep_timeout: 0.2
    # Seconds (wall) between real-time factor reports in the log.
    report_period: 5.0
