# Overrides of config/controller.yaml for the MuJoCo simulator, given after it:
#   controller_node --ros-args --params-file config/controller.yaml --params-file config/controller_sim.yaml
# Only what differs from the paper's real-robot settings is here.
controller_node:
  ros__parameters:
    admittance:
      # Off in simulation: closing the fingers on the lift_tray handles presses them onto the plate
      # with ~55 N, the admittance (300 N/m) yields the hand by 6 cm within 40 ms, and the following
      # impacts trip the 120 N guard; replaying the scripted demonstrations through the controller
      # then fails, and succeeds with it off (docs/controller.md). On hardware keep it on.
      enabled: false
    inputs:
      # A command reaches the simulator on its next 10 ms tick after the DDS hop: carry the state
      # forward over that too (mof_core/control/latency.py; docs/controller.md, "Latency
      # compensation": harmless in lockstep, needed with tens of ms of transport delay).
      command_latency_s: 0.02
