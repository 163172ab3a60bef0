# Poses of named objects at one instant: the task objects in simulation (sim_bridge_node), a pose
# estimator or motion capture on a real robot. Topic: /mof/object_poses.
# header.stamp: time the poses hold (the clock of /joint_states and /odom; sim time in simulation).
# header.frame_id: the frame the poses are expressed in. The stack publishes and expects "base":
# the robot base frame at header.stamp (the frame of ee_left / ee_right and of the episode
# store's objects/<name>): base_T_object = (odom_T_base)^-1 odom_T_object.
std_msgs/Header header
# One name per pose, e.g. tray; poses[i] is the pose of names[i] (same length, names distinct).
string[] names
geometry_msgs/Pose[] poses
