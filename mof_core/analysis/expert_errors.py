"""Per-expert denoising error of a MoF policy: which expert carries the error of the fused noise.

On held-out windows, with the training construction of `MoFPolicy.denoising_terms` (x̃₀ in the
normalized canonical frame, ε ~ N(0, I), k ~ U{0..K−1}, x̃_k), every expert m's prediction is
mapped to the canonical frame, u_m = ᶜ𝐓̃_m(ε̂_m(ᵐ𝒯̃_c(x̃_k))), and fused, f = Σ_m w_m u_m.
Reported: the RMS error ‖u_m − ε‖ of every expert, of the fused prediction, and the mean weights
(all in normalized canonical units; the noise map is orthogonal under a shared / canonical scale,
so an expert's error in its own frame is the same number).

Why a uniform ensemble cannot hide one weak expert (App. B.3's λ_aux = 1). Take M experts with
weights 1/M, expert b stuck at an error δ_b and the others free. Per sample, the stationary point
of L_mix + λ L_aux = ‖f − ε‖² + λ Σ_m ‖u_m − ε‖² over a free expert's error δ is
(2/M)·e_f + 2λδ = 0 with e_f = (δ_b + (M−1)δ)/M, so

    e_f = M λ / (M² λ + M − 1) · δ_b                 (M = 4, λ = 1: e_f = 4/19 δ_b ≈ 0.21 δ_b)

The free experts cancel only part of the weak one's error because the auxiliary loss holds each
of them to its own target; a router (MoF-MoE) can set w_b ≈ 0 instead. `fused_error_bound`
gives the factor.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from mof_core.data.sampler import SequenceSampler


@dataclass
class ExpertErrors:
    """RMS noise-prediction errors (normalized canonical units) over the evaluated samples."""

    expert_names: tuple[str, ...]
    expert_rms: dict[str, float]
    fused_rms: float
    mean_weights: dict[str, float]
    n_samples: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def fused_error_bound(n_experts: int, lambda_aux: float) -> float:
    """e_f / δ_b of the module docstring: the share of one stuck expert's error that a uniform
    ensemble of ``n_experts`` keeps at the stationary point of L_mix + λ_aux·L_aux."""
    if n_experts < 1 or lambda_aux < 0:
        raise ValueError(f"need n_experts >= 1 and lambda_aux >= 0, got {n_experts}, {lambda_aux}")
    m, lam = float(n_experts), float(lambda_aux)
    return m * lam / (m * m * lam + m - 1) if (m * m * lam + m - 1) > 0 else 1.0


@torch.no_grad()
def evaluate_expert_errors(
    policy: Any,
    sampler: SequenceSampler,
    indices: Sequence[int] | np.ndarray | None = None,
    seed: int = 0,
    repeats: int = 4,
    batch_size: int = 64,
) -> ExpertErrors:
    """Per-expert and fused RMS noise errors of ``policy`` on the sampler's windows ``indices``,
    each window noised ``repeats`` times (seeded: the result depends on weights, windows, seed)."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    idx = np.arange(len(sampler)) if indices is None else np.asarray(indices, dtype=np.int64)
    if idx.size == 0:
        raise ValueError("no windows to evaluate")
    keys = (*policy.config.obs_keys, "action")
    was_training = policy.training
    policy.eval()
    names = tuple(policy.expert_names)
    sq = np.zeros(len(names))
    sq_fused, w_sum, n = 0.0, np.zeros(len(names)), 0
    try:
        for r in range(repeats):
            for b, start in enumerate(range(0, idx.size, batch_size)):
                raw = sampler.batch(idx[start : start + batch_size])
                batch = {k: torch.from_numpy(np.ascontiguousarray(raw[k])).float() for k in keys}
                gen = torch.Generator().manual_seed(seed * 1_000_003 + r * 10_007 + b)
                t = policy.denoising_terms(batch, gen)
                err = (t.expert_noise_canonical - t.eps[None]) ** 2  # (E, B, H, D)
                sq += err.mean(dim=(2, 3)).sum(dim=1).double().numpy()
                sq_fused += float(((t.fused - t.eps) ** 2).mean(dim=(1, 2)).sum())
                w_sum += t.weights.sum(dim=0).double().numpy()
                n += t.eps.shape[0]
    finally:
        policy.train(was_training)
    return ExpertErrors(
        expert_names=names,
        expert_rms={m: float(np.sqrt(sq[i] / n)) for i, m in enumerate(names)},
        fused_rms=float(np.sqrt(sq_fused / n)),
        mean_weights={m: float(w_sum[i] / n) for i, m in enumerate(names)},
        n_samples=n,
    )


def main(argv: list[str] | None = None) -> int:
    """``python -m mof_core.analysis.expert_errors CHECKPOINT --data STORE [--val-episodes N] [--json]``:
    the errors on the last N episodes of the store (the held-out ones of `mof train`)."""
    import argparse
    import json

    from mof_core.data.store import EpisodeStore
    from mof_core.train.action_error import window_indices
    from mof_core.train.checkpoint import load_policy
    from mof_core.train.setup import split_episodes

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--data", required=True, help="episode store (zarr)")
    parser.add_argument("--val-episodes", type=int, default=8)
    parser.add_argument("--windows", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    policy = load_policy(args.checkpoint, "cpu")
    store = EpisodeStore.open(args.data)
    _, val = split_episodes(store.n_episodes, args.val_episodes)
    cfg = policy.config
    sampler = SequenceSampler(store, n_obs_steps=cfg.n_obs_steps, horizon=cfg.horizon, keys=cfg.obs_keys, episodes=val)
    res = evaluate_expert_errors(policy, sampler, window_indices(len(sampler), args.windows), args.seed, args.repeats)
    out = {**res.to_dict(), "uniform_bound": fused_error_bound(len(res.expert_names), cfg.lambda_aux)}
    if args.json:
        print(json.dumps(out))
    else:
        for m in res.expert_names:
            print(f"{m:>10}: RMS {res.expert_rms[m]:.4f}  mean weight {res.mean_weights[m]:.3f}")
        print(f"{'fused':>10}: RMS {res.fused_rms:.4f}  (uniform-ensemble share of one stuck expert's error: "
              f"{out['uniform_bound']:.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
