"""From a run config and an episode store to what the loop needs: policy, samplers, normalizer.

Checks first that the store fits the policy (same action layout, every observation key present
with the width the policy expects), then splits episodes (the last ``val_episodes`` are held
out), builds the sequence sampler with the policy's ``n_obs_steps`` and ``horizon``, fits the
frame normalizer on the training windows in every frame the policy needs (or takes it from the
checkpoint when resuming, so a resumed run normalizes exactly as before), and builds the policy
with the normalizer set.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from mof_core.data.sampler import SequenceSampler
from mof_core.data.stats import fit_normalizer
from mof_core.data.store import EpisodeStore
from mof_core.normalizer import FrameNormalizer
from mof_core.train.checkpoint import LoadedCheckpoint, build_policy_from_config
from mof_core.train.config import RunConfig


@dataclass
class TrainingSetup:
    policy: nn.Module
    policy_config: Any
    sampler: SequenceSampler
    val_sampler: SequenceSampler | None
    normalizer: FrameNormalizer


def check_store_fits(policy_config: Any, store: EpisodeStore) -> None:
    """ValueError naming what of the store does not fit the policy config."""
    want = policy_config.action_layout.channel_names
    if tuple(store.channel_names) != tuple(want):
        raise ValueError(
            f"store {store.path} has action layout {list(store.channel_names)[:4]}… ({len(store.channel_names)}-D) "
            f"but the policy config uses layout {policy_config.layout!r} ({len(want)}-D)"
        )
    missing = [k for k in policy_config.obs_keys if k not in store.keys]
    if missing:
        raise ValueError(f"store {store.path} lacks the observation keys {missing} the policy uses (it has {list(store.keys)})")
    if store.n_episodes == 0:
        raise ValueError(f"store {store.path} has no episodes")
    widths = {"gripper": policy_config.gripper_obs_width, "joint_pos": policy_config.joint_pos_dim}
    for key, width in widths.items():
        if key in policy_config.obs_keys:
            got = store.array(key).shape[1]
            if got != width:
                raise ValueError(f"store {store.path}: {key!r} has {got} channels, the policy config expects {width} "
                                 f"(set policy.{'gripper_obs_dim' if key == 'gripper' else 'joint_pos_dim'}={got})")


def split_episodes(n_episodes: int, val_episodes: int) -> tuple[list[int], list[int]]:
    """(train, validation) episode indices: the last ``val_episodes`` are held out."""
    if val_episodes >= n_episodes:
        raise ValueError(f"val_episodes={val_episodes} leaves no training episode (the store has {n_episodes})")
    cut = n_episodes - val_episodes
    return list(range(cut)), list(range(cut, n_episodes))


def prepare_training(run_config: RunConfig, store: EpisodeStore, resume: LoadedCheckpoint | None = None,
                     progress: bool = True, max_normalizer_samples: int | None = 200_000) -> TrainingSetup:
    from mof_core.policy.config import PolicyConfig

    policy_config = PolicyConfig.from_dict(run_config.policy)
    check_store_fits(policy_config, store)
    train_eps, val_eps = split_episodes(store.n_episodes, run_config.train.val_episodes)
    kwargs: dict[str, Any] = {"n_obs_steps": policy_config.n_obs_steps, "horizon": policy_config.horizon, "keys": policy_config.obs_keys}
    sampler = SequenceSampler(store, episodes=train_eps, **kwargs)
    val_sampler = SequenceSampler(store, episodes=val_eps, **kwargs) if val_eps else None
    if resume is not None:
        normalizer = resume.normalizer
    else:
        normalizer = fit_normalizer(sampler, policy_config.frames_needed, max_samples=max_normalizer_samples,
                                    position_scale_mode=run_config.train.normalizer_position_scale,
                                    canonical=policy_config.canonical, progress=progress)
        if run_config.train.normalizer_position_scale_m is not None:
            normalizer = normalizer.with_position_scale(run_config.train.normalizer_position_scale_m)
    torch.manual_seed(run_config.train.seed)  # the initial weights depend on the seed only
    policy = build_policy_from_config(policy_config.to_dict())
    policy.set_normalizer(normalizer)
    return TrainingSetup(policy, policy_config, sampler, val_sampler, normalizer)
