"""mof_ros: thin ROS 2 nodes (policy_node, controller_node) over mof_core.

A node converts messages, holds parameters and timers, and calls the core; nothing else.
"""
