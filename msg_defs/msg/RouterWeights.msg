# Frame-expert weights of the MoF router for one action chunk.
std_msgs/Header header
string[] expert_names
# Late-phase mean over the last 4 denoising steps; sums to 1.
float32[] weights
# steps x experts, row-major: the weights of every denoising step.
float32[] per_step
uint32 steps
# router | uniform | single
string mode
