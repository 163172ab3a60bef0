"""Neural network pieces of the MoF policy: denoisers (U-Net, DiT), encoders, router, stacked experts."""
