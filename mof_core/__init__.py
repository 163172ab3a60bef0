"""mof_core: the ROS-free library of the Mixture of Frames Policy (MoF).

Frame math (rotation, action_space, frames, normalizer), the policy and its baselines
(models/, policy, diffusion), data and training (data/, train/), and the whole-body
controller math (control/). Nothing here imports rclpy.
"""

__version__ = "0.1.0"
