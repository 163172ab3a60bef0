"""`mof bench policy`: what one action chunk costs (per-chunk latency of MoF and of DP).

For every requested config (a policy preset: ``paper``, ``small``, ``tiny``, ``real``) this
builds, with random weights and a normalizer fitted on synthetic chunks,

* the MoF policy of the preset (default initialization plus N(0, 0.02²) on every weight), sampled with the per-expert loop (``naive_loop``: every expert
  is called as its own module at every DDIM step) and with the stacked experts (``batched``:
  one computation per step for all experts, FiLM for all steps at once), and
* the single-expert Diffusion Policy of the same size (``dp_single``, variant ``dp_<canonical>``),

and times ``predict_action`` on one observation window (batch 1) end to end: observation
encoding, every denoising step, the frame changes and the fusion. It reports median and p90
per chunk (ms), the ratio batched/naive, parameter counts, and the max abs difference between
the actions (and router weights) of the two MoF paths for the same initial noise.

Threads: ``torch.set_num_threads(--threads)`` (2 by default, the CI machine), inference mode.
The machine is shared: run it when it is quiet, and read the p90 next to the median. On a
loaded machine OpenMP's default spin-waiting makes every multi-threaded figure erratic (a
descheduled thread stalls each parallel region); ``OMP_WAIT_POLICY=PASSIVE`` (set before the
process starts) gives stable figures there. The report records the load and the policy.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from mof_core.frames import pose_to_vector
from mof_core.models.skinny_gemm import kernel_available
from mof_core.normalizer import FrameNormalizer
from mof_core.policy import build_policy, preset
from mof_core.policy.config import PRESETS, PolicyConfig
from mof_core.rotation import axis_angle_to_matrix


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", action="append", choices=sorted(PRESETS), help="policy preset (repeatable; default paper and small)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--repeats", type=int, default=5, help="timed chunks per path")
    parser.add_argument("--warmup", type=int, default=1, help="untimed chunks per path first")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--batch", type=int, default=1, help="observation windows per chunk call")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-dp", action="store_true", help="skip the single-expert DP timing")


def _poses(rng: np.random.Generator, n: int, centre: tuple[float, float, float]) -> np.ndarray:
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = axis_angle_to_matrix(axis * rng.uniform(0, np.pi, size=(n, 1)))
    T[:, :3, 3] = np.asarray(centre) + rng.uniform(-0.3, 0.3, size=(n, 3))
    return T


def synthetic_observation(config: PolicyConfig, batch: int, seed: int) -> dict[str, torch.Tensor]:
    """One observation window per batch entry with every key the config uses (random content)."""
    rng = np.random.default_rng(seed)
    t = config.n_obs_steps
    obs: dict[str, torch.Tensor] = {
        "ee_left": torch.tensor(_poses(rng, batch * t, (0.5, 0.2, 1.0)).reshape(batch, t, 4, 4), dtype=torch.float32),
        "ee_right": torch.tensor(_poses(rng, batch * t, (0.5, -0.2, 1.0)).reshape(batch, t, 4, 4), dtype=torch.float32),
        "gripper": torch.tensor(rng.uniform(0, 1, (batch, t, config.gripper_obs_width)), dtype=torch.float32),
        "base_pose": torch.tensor(_poses(rng, batch * t, (0.0, 0.0, 0.0)).reshape(batch, t, 4, 4), dtype=torch.float32),
        "joint_pos": torch.tensor(rng.normal(size=(batch, t, config.joint_pos_dim)), dtype=torch.float32),
    }
    for cam in config.vision.cameras:
        h, w = (84, 84) if cam.crop is None or cam.crop[0] <= 84 else cam.crop
        obs[f"images/{cam.name}"] = torch.tensor(rng.integers(0, 256, (batch, t, h, w, 3)), dtype=torch.uint8)
    if config.pointcloud.enabled:
        obs[f"points/{config.pointcloud.camera}"] = torch.tensor(rng.normal(size=(batch, t, 2 * config.pointcloud.n_points, 3)), dtype=torch.float32)
    return {k: v for k, v in obs.items() if k in config.obs_keys}


def synthetic_normalizer(config: PolicyConfig, n: int = 256, seed: int = 1) -> FrameNormalizer:
    """A normalizer fitted on chunks that move each hand along its own x axis."""
    rng = np.random.default_rng(seed)
    ee_l, ee_r = _poses(rng, n, (0.5, 0.2, 1.0)), _poses(rng, n, (0.5, -0.2, 1.0))
    layout = config.action_layout
    steps = []
    for k in range(1, config.horizon + 1):
        d = np.eye(4)
        d[0, 3] = 0.01 * k
        parts = [pose_to_vector(ee_l @ d), pose_to_vector(ee_r @ d), np.ones((n, 2 * layout.gripper_dim))]
        if layout.points:
            parts.append(np.tile([1.0, 0.0, 1.2], (n, 1)))
        steps.append(np.concatenate(parts, axis=-1))
    return FrameNormalizer.fit_from_chunks(layout, np.stack(steps, axis=1), ee_l, ee_r, config.frames_needed)


def _time_chunks(fn: Any, repeats: int, warmup: int, desc: str) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in tqdm(range(repeats), desc=desc, file=sys.stderr, leave=False):
        start = time.perf_counter()
        fn()
        out.append((time.perf_counter() - start) * 1e3)
    return out


def _stats(ms: list[float]) -> dict[str, float]:
    return {"median_ms": round(statistics.median(ms), 2), "p90_ms": round(float(np.percentile(ms, 90)), 2),
            "min_ms": round(min(ms), 2), "n": len(ms)}


def _perturb_(policy: torch.nn.Module, seed: int, std: float = 0.02) -> None:
    """Add N(0, std²) to every weight: zero-initialised layers (the router head, DiT's adaLN-Zero
    and output layers) would otherwise make the two MoF paths agree trivially."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(torch.randn(p.shape, generator=g) * std)


def bench_config(name: str, repeats: int, warmup: int, batch: int, seed: int, with_dp: bool) -> dict[str, Any]:
    torch.manual_seed(seed)
    config = preset(name)
    policy = build_policy(config).eval()
    _perturb_(policy, seed)
    policy.set_normalizer(synthetic_normalizer(config))
    obs = synthetic_observation(config, batch, seed)
    result: dict[str, Any] = {
        "experts": list(policy.expert_names), "denoiser": config.denoiser, "horizon": config.horizon,
        "denoising_steps": config.scheduler.num_inference_steps, "batch": batch,
        "cameras": [c.name for c in config.vision.cameras], "parameters": policy.parameter_counts(),
    }
    outs = {}
    with torch.inference_mode():
        for path in ("loop", "batched"):
            def run(path: str = path) -> Any:
                return policy.predict_action(obs, generator=torch.Generator().manual_seed(seed), execution=path)

            outs[path] = run()
        # interleave the two paths so that a load change on the shared machine hits both alike
        times: dict[str, list[float]] = {"loop": [], "batched": []}
        for _ in range(warmup):
            for path in times:
                policy.predict_action(obs, generator=torch.Generator().manual_seed(seed), execution=path)
        for _ in tqdm(range(repeats), desc=f"{name}: MoF loop/batched", file=sys.stderr, leave=False):
            for path in times:
                start = time.perf_counter()
                policy.predict_action(obs, generator=torch.Generator().manual_seed(seed), execution=path)
                times[path].append((time.perf_counter() - start) * 1e3)
        result["naive_loop"] = _stats(times["loop"])
        result["batched"] = _stats(times["batched"])
        result["ratio_batched_over_naive"] = round(result["batched"]["median_ms"] / result["naive_loop"]["median_ms"], 3)
        result["max_abs_diff_actions"] = float((outs["loop"].actions - outs["batched"].actions).abs().max())
        result["max_abs_diff_router_weights"] = float((outs["loop"].router_weights - outs["batched"].router_weights).abs().max())
        if with_dp:
            dp_config = preset(name, f"dp_{config.canonical}")
            dp = build_policy(dp_config).eval()
            dp.set_normalizer(synthetic_normalizer(dp_config))
            dp_obs = synthetic_observation(dp_config, batch, seed)
            ms = _time_chunks(lambda: dp.predict_action(dp_obs, generator=torch.Generator().manual_seed(seed)),
                              repeats, warmup, f"{name}: DP single expert")
            result["dp_single"] = _stats(ms)
            result["dp_single"]["parameters"] = dp.parameter_counts()["total"]
    return result


def run(args: argparse.Namespace) -> int:
    if args.repeats < 1 or args.warmup < 0 or args.threads < 1 or args.batch < 1:
        print("mof bench policy: --repeats, --threads and --batch must be ≥ 1, --warmup ≥ 0", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    names = args.config or ["paper", "small"]
    report: dict[str, Any] = {
        "benchmark": "policy", "torch": torch.__version__, "threads": args.threads, "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(), "repeats": args.repeats, "configs": {},
        "batched_linear_backend": "avx512 kernel" if kernel_available()[0] else f"torch.baddbmm ({kernel_available()[1]})",
        # 1-minute load average before and after: other processes on a shared machine inflate
        # every figure (the per-operator overhead of the loop most)
        "load_average_before": round(os.getloadavg()[0], 2),
        # OpenMP threads spin while waiting by default; on a loaded machine PASSIVE is far faster
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "(default)"),
    }
    for name in names:
        report["configs"][name] = bench_config(name, args.repeats, args.warmup, args.batch, args.seed, not args.no_dp)
    report["load_average_after"] = round(os.getloadavg()[0], 2)
    if args.json:
        print(json.dumps(report))
    else:
        for name, r in report["configs"].items():
            dp = r.get("dp_single", {})
            print(f"{name}: naive {r['naive_loop']['median_ms']} ms (p90 {r['naive_loop']['p90_ms']}), batched "
                  f"{r['batched']['median_ms']} ms (p90 {r['batched']['p90_ms']}), ratio {r['ratio_batched_over_naive']}, "
                  f"DP {dp.get('median_ms', '-')} ms, per-expert params {r['parameters']['per_expert']:,}, "
                  f"max |Δa| {r['max_abs_diff_actions']:.2e}")
    return 0
