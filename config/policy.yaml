# policy_node parameters (ROS 2 params file: `policy_node --ros-args --params-file config/policy.yaml`).
# The simulation defaults: horizon-16 chunks at 5 Hz, a new chunk every 8 actions (1.6 s), as the
# paper's simulation setup. On the real robot the paper uses horizon 32 and replans every 3.2-3.6 s.
policy_node:
  ros__parameters:
    # learned: run the checkpoint below; scripted: the scripted demonstrator of `task`, planned
    # from the live state and published as a learned policy's chunks (router topic silent).
    policy: learned
    # Path of a checkpoint written by `mof train` (a directory with config.json + safetensors).
    checkpoint: ""
    # policy:=scripted only: lift_tray, serving or pouring, and the chunk length.
    task: ""
    horizon: 16
    # cpu or cuda (cuda:0, ...): where the policy runs.
    device: cpu
    # fp32 or bf16: the frame experts' weights at inference (stored once; bf16 keeps the denoising
    # state and the frame maps in fp32, docs/policy.md).
    dtype: fp32
    # Seconds of robot (sim) time between chunks; at most horizon * action_dt.
    replan_period: 1.6
    # Seconds between the actions of a chunk (the training data's action dt).
    action_dt: 0.2
    # Observations older than this (s, robot time) give no chunk.
    max_obs_age: 0.5
    # Largest |stamp - observation step| accepted (s); 0: half of action_dt.
    obs_tolerance: 0.0
    # How often the node checks whether a chunk is due (s).
    check_period: 0.05
    # torch intra-op threads for inference.
    num_threads: 2
    # RB-Y1 MJCF for the forward kinematics; empty: mof_core.robot_model.resolve_model_path().
    model_path: ""
    # The base frame the chunk's targets are expressed in.
    frame_id: base
    joint_states_topic: /joint_states
    odom_topic: /odom
    camera_topic_template: /camera/{camera}/image_raw
    # Real robot only: the head point map (sensor_msgs/PointCloud2); empty: not subscribed.
    pointcloud_topic: ""
    # Object poses (mof_msgs/ObjectPoses, base frame); subscribed only by a checkpoint (or script)
    # that observes objects. sim_bridge_node publishes them; a pose estimator or motion capture on
    # a real robot.
    object_poses_topic: /mof/object_poses
