"""Data: the episode store (zarr), the sequence sampler, dataset statistics, synthetic data.

Submodules are imported on use (`from mof_core.data.store import EpisodeStore`) so that
writing demonstrations does not import torch.
"""
