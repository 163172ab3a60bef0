"""Child process of test_policy_node: publishes the robot's proprioception like a robot would.

    python _sensor_publisher.py SECONDS_OF_ODOM

/joint_states (every joint of the RB-Y1 at its home pose, the arms swaying slowly) and /odom (the
base driving slowly along x) at 50 Hz, wall-clock stamps. /odom stops after SECONDS_OF_ODOM
seconds (a negative value: never), so the policy node's staleness check can be exercised.
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np
import rclpy
from nav_msgs.msg import Odometry
from sensor_msgs.msg import JointState

from mof_core import robot_model as rm
from mof_ros import messages


def main() -> int:
    odom_seconds = float(sys.argv[1])
    rclpy.init()
    node = rclpy.create_node("mof_test_sensor_publisher")
    joints = node.create_publisher(JointState, "/joint_states", 10)
    odom = node.create_publisher(Odometry, "/odom", 10)
    names = rm.ACTUATED_JOINTS + rm.WHEEL_JOINTS + rm.GRIPPER_JOINTS
    home = np.array([rm.HOME_POSITIONS.get(n, 0.0) for n in names])
    start = time.monotonic()
    try:
        while rclpy.ok():
            t = time.monotonic() - start
            now = node.get_clock().now().nanoseconds
            q = home + 0.05 * math.sin(t) * np.array([n.startswith(("left_arm", "right_arm")) for n in names])
            joints.publish(messages.joint_state_to_msg(names, q, np.zeros(len(names)), now))
            if odom_seconds < 0 or t < odom_seconds:
                pose = np.eye(4)
                pose[0, 3] = 0.05 * t
                odom.publish(messages.odometry_to_msg(pose, [0.05, 0, 0], [0, 0, 0], now))
            time.sleep(0.02)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
