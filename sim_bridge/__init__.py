"""sim_bridge: the Rainbow RB-Y1 in MuJoCo, standing in for the hardware."""
