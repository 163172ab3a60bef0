"""Whole-body controller math (ROS-free): chunk scheduling, interpolation, low-pass, admittance,
differential IK QP (Pinocchio + daqp), differential drive, wrench guard, and the full 100 Hz cycle
`WholeBodyController`. See docs/controller.md."""
