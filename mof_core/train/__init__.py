"""Training: typed config, loop (AdamW, cosine + warmup, EMA, gradient accumulation), checkpoints,
`mof train` / `mof eval`, and DDP over torchrun (gloo on CPU, NCCL on GPUs)."""
