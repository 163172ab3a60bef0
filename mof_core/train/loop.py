"""The training loop: AdamW, cosine schedule with warmup, EMA, gradient accumulation, DDP.

One optimizer step n (n = 0 … steps − 1):

    lr_n = lr · m(n)                                     (`mof_core.train.schedule`)
    g    = (1/A) Σ_{a<A} ∇ L(batch_{n,a})                A = grad_accum_steps, averaged over
                                                         ranks by DDP's all-reduce
    θ   ← AdamW(θ, g; lr_n, β = (0.95, 0.999), wd = 1e-6)
    θ̄   ← EMA(θ̄, θ)                                      (`mof_core.train.ema`)

L is the policy's ``compute_loss(batch)["loss"]`` (for MoF: L_mix + λ_aux L_aux).

Data: an epoch is a seeded permutation of the sampler's windows, ``randperm(N, seed(seed, epoch))``;
rank r of W takes entries r, r + W, … of it, ``batch_size`` at a time (a short tail is dropped).
The position in the permutation, the optimizer moments, the schedule and EMA steps and the
global torch RNG (which ``compute_loss`` draws its diffusion noise and timesteps from) are all
in the checkpoint, so training k steps, saving, and resuming for the rest gives bitwise the same
weights as training straight through.
"""

from __future__ import annotations

import contextlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from mof_core.data.sampler import SequenceSampler
from mof_core.normalizer import FrameNormalizer
from mof_core.train.checkpoint import (
    LoadedCheckpoint,
    TrainState,
    optimizer_from_tensors,
    optimizer_to_tensors,
    point_latest,
    save_checkpoint,
)
from mof_core.train.config import RunConfig
from mof_core.train.ddp import DistributedContext, all_reduce_mean, wrap_for_training
from mof_core.train.ema import EMA
from mof_core.train.schedule import CosineWarmupSchedule

_SEED_STRIDE = 1_000_003


def epoch_permutation(n: int, seed: int, epoch: int) -> torch.Tensor:
    """The seeded permutation of the windows for one epoch (the same on every rank)."""
    g = torch.Generator().manual_seed(seed * _SEED_STRIDE + epoch)
    return torch.randperm(n, generator=g)


class BatchStream:
    """Batches of sample indices for one rank, resumable from (epoch, position)."""

    def __init__(self, n: int, batch_size: int, seed: int, rank: int = 0, world_size: int = 1,
                 epoch: int = 0, position: int = 0) -> None:
        per_rank = n // world_size
        if per_rank < batch_size:
            raise ValueError(
                f"the dataset has {n} training windows: fewer than batch_size {batch_size} × {world_size} process(es)"
            )
        self.n, self.batch_size, self.seed = n, batch_size, seed
        self.rank, self.world_size = rank, world_size
        self.epoch, self.position = epoch, position
        self._perm: torch.Tensor | None = None

    def _shard(self) -> torch.Tensor:
        if self._perm is None:
            self._perm = epoch_permutation(self.n, self.seed, self.epoch)[self.rank::self.world_size]
        return self._perm

    def next(self) -> np.ndarray:
        shard = self._shard()
        if self.position + self.batch_size > shard.numel():
            self.epoch += 1
            self.position = 0
            self._perm = None
            shard = self._shard()
        out = shard[self.position:self.position + self.batch_size].numpy()
        self.position += self.batch_size
        return out


def to_torch_batch(batch: dict[str, np.ndarray], device: str | torch.device) -> dict[str, torch.Tensor]:
    """numpy batch → torch: float arrays to float32, images stay uint8."""
    out = {}
    for k, v in batch.items():
        t = torch.from_numpy(np.ascontiguousarray(v))
        if t.is_floating_point():
            t = t.float()
        out[k] = t.to(device, non_blocking=True)
    return out


@dataclass
class TrainResult:
    """What a run leaves behind."""

    steps: int
    final_loss: float
    checkpoint: Path | None
    history: list[dict[str, float]] = field(default_factory=list)


def _val_loss(policy: nn.Module, sampler: SequenceSampler, batch_size: int, device: str, seed: int) -> float:
    """Mean compute_loss over (up to 8 batches of) the validation windows, with fixed noise."""
    was_training = policy.training
    policy.eval()
    losses = []
    idx = np.arange(len(sampler))
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for start in range(0, min(len(idx), 8 * batch_size), batch_size):
            batch = to_torch_batch(sampler.batch(idx[start:start + batch_size]), device)
            losses.append(float(policy.compute_loss(batch)["loss"]))  # type: ignore[operator]
    policy.train(was_training)
    return float(np.mean(losses)) if losses else math.nan


def train(
    policy: nn.Module,
    sampler: SequenceSampler,
    normalizer: FrameNormalizer,
    run_config: RunConfig,
    out_dir: str | Path | None,
    *,
    ctx: DistributedContext | None = None,
    resume: LoadedCheckpoint | None = None,
    val_sampler: SequenceSampler | None = None,
    progress: bool = True,
    stop_after: int | None = None,
    extra: dict[str, Any] | None = None,
) -> TrainResult:
    """Train ``policy`` (already built, normalizer set) on ``sampler`` for ``run_config.train.steps``.

    Checkpoints go to ``out_dir/checkpoints/step_<n>`` every ``checkpoint_every`` steps and at the
    end, and ``out_dir/latest`` points at the newest; ``out_dir/metrics.jsonl`` gets one line per
    log interval. ``resume`` continues from a checkpoint loaded with ``for_resume=True``;
    ``stop_after`` ends the run (with a checkpoint) after that many steps, as an interruption.
    """
    cfg = run_config.train
    ctx = ctx or DistributedContext(device=cfg.device)
    device = ctx.device
    torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed * _SEED_STRIDE + 7919 * ctx.rank)
    policy.to(device)
    policy.train()
    params = [p for p in policy.parameters() if p.requires_grad]
    # fused: one kernel for the whole AdamW update of every parameter (torch ≥ 2.4 on CPU and
    # CUDA). Measured on the lowdim MoF (408 tensors, 2.9 M parameters, one core): 11 ms a step
    # against 39 ms for foreach and ~70 ms for the per-tensor loop torch picks on a CPU by default,
    # of a ~220 ms step. The same algorithm: the updates agree to float round-off.
    optimizer = torch.optim.AdamW(params, lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay,
                                  fused=torch.device(device).type in ("cpu", "cuda"))
    schedule = CosineWarmupSchedule(optimizer, cfg.warmup_steps, cfg.steps)
    ema = EMA(policy, power=cfg.ema_power, max_decay=cfg.ema_max_decay) if cfg.use_ema else None
    stream = BatchStream(len(sampler), cfg.batch_size, cfg.seed, ctx.rank, ctx.world_size)
    start = 0
    if resume is not None:
        state = resume.train_state
        if state is None:
            raise ValueError("resume needs a checkpoint loaded with for_resume=True")
        policy.load_state_dict(resume.raw_weights)
        optimizer_from_tensors(optimizer, {k: v.to(device) for k, v in state.optimizer_state.items()},
                               state.optimizer_param_groups)
        schedule.load_state_dict({"step": state.schedule_step})
        if ema is not None:
            ema.load_state_dict({k: v.to(device) for k, v in resume.ema_weights.items()}, state.ema_step)
        stream.epoch, stream.position = state.epoch, state.epoch_position
        if state.torch_rng_state is not None and ctx.world_size == 1:
            torch.set_rng_state(state.torch_rng_state)
        start = state.step
        if start >= cfg.steps:
            raise ValueError(f"checkpoint is at step {start}, the run has only {cfg.steps} steps: raise train.steps to continue")
    module = wrap_for_training(policy, ctx)
    out = Path(out_dir) if out_dir is not None else None
    if out is not None and ctx.is_main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "run_config.json").write_text(json.dumps(run_config.to_dict(), indent=2))
    history: list[dict[str, float]] = []
    last_ckpt: Path | None = None
    end = cfg.steps if stop_after is None else min(cfg.steps, start + stop_after)
    bar = tqdm(range(start, end), desc=f"train {run_config.name or ''}".strip(), initial=start, total=cfg.steps,
               disable=not (progress and ctx.is_main), dynamic_ncols=True)
    loss_sum, loss_n = 0.0, 0
    loss_value = math.nan

    def checkpoint(step: int) -> Path | None:
        if out is None or not ctx.is_main:
            return None
        opt_tensors, groups = optimizer_to_tensors(optimizer)
        state = TrainState(step=step, schedule_step=schedule.step, ema_step=ema.step if ema else 0,
                           epoch=stream.epoch, epoch_position=stream.position, optimizer_param_groups=groups,
                           optimizer_state=opt_tensors, torch_rng_state=torch.get_rng_state())
        info = {"loss": loss_value, **(extra or {})}
        if val_sampler is not None:
            info["val_loss"] = _val_loss(policy, val_sampler, cfg.batch_size, device, cfg.seed)
        path = save_checkpoint(out / "checkpoints" / f"step_{step:07d}", policy, run_config, normalizer,
                               ema.state_dict() if ema else None, state, extra=info)
        point_latest(out, path)
        return path

    for step in bar:
        for micro in range(cfg.grad_accum_steps):
            batch = to_torch_batch(sampler.batch(stream.next()), device)
            last_micro = micro == cfg.grad_accum_steps - 1
            sync = contextlib.nullcontext() if (last_micro or not ctx.enabled) else module.no_sync()  # type: ignore[operator]
            with sync:
                losses = module(batch)
                loss = losses["loss"]
                if not torch.isfinite(loss):
                    raise FloatingPointError(f"loss is {float(loss)} at step {step}: stopping (lower train.lr?)")
                (loss / cfg.grad_accum_steps).backward()
            loss_sum += float(loss.detach())
            loss_n += 1
        if cfg.grad_clip_norm > 0:
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip_norm, foreach=True)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        schedule.advance()
        if ema is not None:
            ema.update(policy)
        done = step + 1
        if done % cfg.log_every == 0 or done == end:
            loss_value = all_reduce_mean(loss_sum / max(loss_n, 1), ctx)
            record = {"step": done, "loss": loss_value, "lr": schedule.last_lr()[0]}
            history.append(record)
            loss_sum, loss_n = 0.0, 0
            bar.set_postfix(loss=f"{loss_value:.4f}", lr=f"{record['lr']:.2e}")
            if out is not None and ctx.is_main:
                with open(out / "metrics.jsonl", "a") as f:
                    f.write(json.dumps(record) + "\n")
        if cfg.checkpoint_every and done % cfg.checkpoint_every == 0 and done != end:
            last_ckpt = checkpoint(done) or last_ckpt
    bar.close()
    if end > start:
        last_ckpt = checkpoint(end) or last_ckpt
    ctx.barrier()
    return TrainResult(steps=end, final_loss=loss_value, checkpoint=last_ckpt, history=history)
