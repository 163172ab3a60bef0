"""`mof bench policy`: what one action chunk costs (per-chunk latency of MoF and of DP) and
how much memory the policy takes at inference.

For every requested config (a policy preset: ``paper``, ``small``, ``tiny``, ``real``) this
builds, with random weights and a normalizer fitted on synthetic chunks,

* the MoF policy of the preset (default initialization plus N(0, 0.02²) on every weight),
  sampled with the per-expert loop in fp32 (``naive_loop``: every expert is called as its own
  module at every DDIM step, the reference) and with the stacked experts for every ``--dtype``
  (``batched``, ``batched_bf16``: one computation per step for all experts, FiLM for all steps
  at once; on ``--device cuda`` also ``cuda_graph[_bf16]``, the whole sampling loop replayed as
  one CUDA graph, `mof_core.policy.static_sampling`), and
* the single-expert Diffusion Policy of the same size (variant ``dp_<canonical>``), as its
  module runs it (``dp_single[_bf16]``) and through the same stacked kernels
  (``dp_single_batched[_bf16]``),

and times ``predict_action`` on one observation window (batch 1) end to end: observation
encoding, every denoising step, the frame changes and the fusion. The paths are interleaved
(each repeat runs every path once) so a load change hits all alike. It reports median, p90
and min per chunk (ms), the ratios (``ratios``: every MoF path over the naive loop and over
both DP figures of its dtype), parameter counts, and the action / router-weight difference
of every path to the fp32 naive loop for the same initial noise (max abs, and relative to the
largest action magnitude).

Memory (``memory``, unless ``--no-memory``): the fp32 policy is written as a checkpoint to a
temporary directory and, per dtype, a fresh process (``python -m mof_core.bench.policy
--memory-probe …``) loads it for inference (`mof_core.policy.inference`: one copy of the
weights, in that dtype), samples two chunks and reports its peak RSS (VmHWM) next to the bytes
of the policy's weights, also as the peak above the process's RSS before loading (the
interpreter, torch and diffusers: ~0.3 GB before any weight).

Threads: ``torch.set_num_threads(--threads)`` (2 by default, the CI machine), inference mode.
The machine is shared: run it when it is quiet, and read the p90 next to the median. On a
loaded machine OpenMP's default spin-waiting makes every multi-threaded figure erratic (a
descheduled thread stalls each parallel region); ``OMP_WAIT_POLICY=PASSIVE`` is steady but pays a
thread wake-up per parallel region; `scripts/env.sh`'s short spin (``GOMP_SPINCOUNT=3000``) is
both steady and close to the default's speed. The report records the load, the policy and the
spin count.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from mof_core.frames import pose_to_vector
from mof_core.models import fused_norm
from mof_core.models.skinny_gemm import kernel_available, kernel_available_bf16
from mof_core.normalizer import FrameNormalizer
from mof_core.policy import build_policy, preset
from mof_core.policy.config import PRESETS, PolicyConfig
from mof_core.policy.inference import (
    DTYPES,
    load_policy_for_inference,
    peak_rss_bytes,
    rss_bytes,
    weights_bytes,
)
from mof_core.policy.mof import Execution, MoFPolicy
from mof_core.policy.static_sampling import GraphSampler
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
    parser.add_argument("--dtype", action="append", choices=sorted(DTYPES),
                        help="weights' dtype of the batched paths (repeatable; default fp32; the naive loop is always fp32)")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="where the policy runs")
    parser.add_argument("--no-graph", action="store_true", help="cuda: do not time the CUDA-graph sampler")
    parser.add_argument("--compile", action="store_true", help="cuda: torch.compile the captured sampling function")
    parser.add_argument("--no-memory", action="store_true",
                        help="skip the peak-RSS probe (a fresh process per dtype loads a checkpoint of the policy)")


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


def _diff(a: torch.Tensor, b: torch.Tensor) -> dict[str, float]:
    """max |a − b| and that relative to max |b| (b the fp32 reference)."""
    d = float((a.float() - b.float()).abs().max())
    return {"max_abs": d, "max_rel": d / max(float(b.abs().max()), 1e-12)}


def _to(obs: dict[str, torch.Tensor], device: str) -> dict[str, torch.Tensor]:
    return {k: v.to(device) for k, v in obs.items()}


def memory_probe(checkpoint: str, dtype: str, device: str, threads: int, chunks: int, seed: int) -> dict[str, Any]:
    """Run in a fresh process: load the checkpoint for inference (one copy of the weights, in
    `dtype`), sample `chunks` chunks, and report the peak RSS next to the weights' bytes."""
    torch.set_num_threads(threads)
    before = rss_bytes()
    policy = load_policy_for_inference(checkpoint, device, dtype)
    after_load = rss_bytes()
    obs = _to(synthetic_observation(policy.config, 1, seed), device)
    with torch.inference_mode():
        for _ in range(chunks):
            policy.predict_action(obs, generator=torch.Generator().manual_seed(seed), execution="batched")
    wb = weights_bytes(policy)
    peak = peak_rss_bytes()
    return {"dtype": dtype, "weights_bytes": wb, "expert_weights_bytes": policy.stacked_experts().stacked_bytes(),
            "rss_before_load_bytes": before, "rss_after_load_bytes": after_load, "peak_rss_bytes": peak,
            "peak_rss_over_weights": round(peak / wb, 3),
            # the interpreter, torch's libraries and allocator arenas are there before any weight
            "peak_rss_above_start_over_weights": round((peak - before) / wb, 3)}


def _memory(policy: MoFPolicy, dtypes: list[str], device: str, threads: int, seed: int) -> dict[str, Any]:
    from mof_core.train.checkpoint import TrainState, save_checkpoint
    from mof_core.train.config import RunConfig

    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="mof-bench-policy-") as tmp:
        assert policy.normalizer is not None
        save_checkpoint(Path(tmp) / "ckpt", policy, RunConfig(policy=policy.config.to_dict()), policy.normalizer, None, TrainState())
        for dt in dtypes:
            cmd = [sys.executable, "-m", "mof_core.bench.policy", "--memory-probe", str(Path(tmp) / "ckpt"), dt, device,
                   str(threads), str(seed)]
            proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
            if proc.returncode != 0:
                raise RuntimeError(f"memory probe ({dt}) failed: {proc.stderr.strip()[-2000:]}")
            out[dt] = json.loads(proc.stdout.strip().splitlines()[-1])
    return out


def _graph_call(sampler: GraphSampler, obs: dict[str, torch.Tensor], seed: int) -> Callable[[], Any]:
    return lambda: sampler(obs, torch.Generator().manual_seed(seed))


def bench_config(name: str, repeats: int, warmup: int, batch: int, seed: int, with_dp: bool, dtypes: list[str] | None = None,
                 device: str = "cpu", graph: bool = True, compile: bool = False, memory: bool = False,
                 threads: int = 2) -> dict[str, Any]:
    dtypes = dtypes or ["fp32"]
    torch.manual_seed(seed)
    config = preset(name)
    policy = build_policy(config).eval()
    _perturb_(policy, seed)
    policy.set_normalizer(synthetic_normalizer(config))
    obs = synthetic_observation(config, batch, seed)
    result: dict[str, Any] = {
        "experts": list(policy.expert_names), "denoiser": config.denoiser, "horizon": config.horizon,
        "denoising_steps": config.scheduler.num_inference_steps, "batch": batch, "device": device, "dtypes": dtypes,
        "cameras": [c.name for c in config.vision.cameras], "parameters": policy.parameter_counts(),
    }
    with torch.inference_mode():
        policy.predict_action(obs, execution="batched")  # binds the experts' stacked storage (one copy)
    if memory:
        result["memory"] = _memory(policy, dtypes, device, threads, seed)
    policy.to(device)
    dev_obs = _to(obs, device)
    # one policy per dtype (each stores its weights once, in its dtype)
    policies: dict[str, MoFPolicy] = {"fp32": policy}
    for dt in dtypes:
        if dt != "fp32":
            policies[dt] = copy.deepcopy(policy)
            policies[dt].set_inference_dtype(DTYPES[dt], device)
    paths: dict[str, Callable[[], Any]] = {}

    def call(p: MoFPolicy, execution: Execution, o: dict[str, torch.Tensor] = dev_obs) -> Callable[[], Any]:
        return lambda: p.predict_action(o, generator=torch.Generator().manual_seed(seed), execution=execution)

    paths["naive_loop"] = call(policy, "loop")
    for dt in dtypes:
        suffix = "" if dt == "fp32" else f"_{dt}"
        paths[f"batched{suffix}"] = call(policies[dt], "batched")
        if device == "cuda" and graph:
            paths[f"cuda_graph{suffix}"] = _graph_call(GraphSampler(policies[dt], compile=compile), dev_obs, seed)
    if with_dp:
        dp_config = preset(name, f"dp_{config.canonical}")
        dp = build_policy(dp_config).eval()
        _perturb_(dp, seed)
        dp.set_normalizer(synthetic_normalizer(dp_config))
        dp.to(device)
        dp_obs = _to(synthetic_observation(dp_config, batch, seed), device)
        result["dp_parameters"] = dp.parameter_counts()["total"]
        for dt in dtypes:
            dpd = dp if dt == "fp32" else copy.deepcopy(dp)
            if dt != "fp32":
                dpd.set_inference_dtype(DTYPES[dt], device)
            suffix = "" if dt == "fp32" else f"_{dt}"
            # Diffusion Policy as its module runs it, and through the same stacked kernels as MoF
            paths[f"dp_single{suffix}"] = call(dpd, "loop", dp_obs)
            paths[f"dp_single_batched{suffix}"] = call(dpd, "batched", dp_obs)

    def sync() -> None:
        if device == "cuda":
            torch.cuda.synchronize()

    with torch.inference_mode():
        outs = {k: fn() for k, fn in paths.items()}
        sync()
        # interleave the paths so that a load change on the shared machine hits all alike
        times: dict[str, list[float]] = {k: [] for k in paths}
        for _ in range(warmup):
            for fn in paths.values():
                fn()
        for _ in tqdm(range(repeats), desc=f"{name}: {len(paths)} paths", file=sys.stderr, leave=False):
            for k, fn in paths.items():
                sync()
                start = time.perf_counter()
                fn()
                sync()
                times[k].append((time.perf_counter() - start) * 1e3)
    for k in paths:
        result[k] = _stats(times[k])
    naive = result["naive_loop"]["median_ms"]
    ratios: dict[str, float] = {}
    for k in paths:
        if k != "naive_loop" and not k.startswith("dp_single"):
            ratios[f"{k}_over_naive"] = round(result[k]["median_ms"] / naive, 3)
            suffix = "_bf16" if k.endswith("_bf16") else ""
            for dp_key in (f"dp_single{suffix}", f"dp_single_batched{suffix}"):
                if dp_key in result:
                    ratios[f"{k}_over_{dp_key}"] = round(result[k]["median_ms"] / result[dp_key]["median_ms"], 3)
    result["ratios"] = ratios
    # the same ratios of the fastest repeat of each path: on a loaded machine the minimum is the
    # figure least disturbed by other processes
    result["ratios_of_min"] = {
        k: round(result[a]["min_ms"] / result[b]["min_ms"], 3)
        for k in ratios for a, b in [k.split("_over_", 1) if not k.endswith("_over_naive") else (k[: -len("_over_naive")], "naive_loop")]
    }
    result["ratio_batched_over_naive"] = ratios.get("batched_over_naive")
    ref = outs["batched"] if "batched" in outs else outs["naive_loop"]
    result["max_abs_diff_actions"] = _diff(outs["naive_loop"].actions, ref.actions)["max_abs"]
    result["max_abs_diff_router_weights"] = _diff(outs["naive_loop"].router_weights, ref.router_weights)["max_abs"]
    diffs: dict[str, Any] = {}
    for k, o in outs.items():
        if k not in ("naive_loop", "batched") and not k.startswith("dp_single"):
            diffs[k] = {"actions": _diff(o.actions, outs["naive_loop"].actions),
                        "router_weights": _diff(o.router_weights, outs["naive_loop"].router_weights)}
    result["diff_to_fp32_naive"] = diffs
    return result


def _backend(available: tuple[bool, str], fallback: str = "torch.baddbmm") -> str:
    """A kernel's `available()` as the report's backend: its label, or the torch fallback and why not."""
    ok, label = available
    return label if ok else f"{fallback} ({label})"


def run(args: argparse.Namespace) -> int:
    if args.repeats < 1 or args.warmup < 0 or args.threads < 1 or args.batch < 1:
        print("mof bench policy: --repeats, --threads and --batch must be ≥ 1, --warmup ≥ 0", file=sys.stderr)
        return 2
    if args.device == "cuda" and not torch.cuda.is_available():
        print("mof bench policy: --device cuda, but torch sees no CUDA device", file=sys.stderr)
        return 2
    dtypes = list(dict.fromkeys(args.dtype or ["fp32"]))
    torch.set_num_threads(args.threads)
    names = args.config or ["paper", "small"]
    report: dict[str, Any] = {
        "benchmark": "policy", "torch": torch.__version__, "threads": args.threads, "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(), "repeats": args.repeats, "configs": {}, "device": args.device,
        "gpu": torch.cuda.get_device_name() if args.device == "cuda" else None,
        "batched_linear_backend": _backend(kernel_available()),
        "batched_linear_backend_bf16": _backend(kernel_available_bf16()),
        "group_norm_mish_backend": _backend(fused_norm.kernel_available(), "torch operators"),
        # 1-minute load average before and after: other processes on a shared machine inflate
        # every figure (the per-operator overhead of the loop most)
        "load_average_before": round(os.getloadavg()[0], 2),
        # how long idle OpenMP threads spin before they sleep: the 2-thread figures depend on it
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "(default)"),
        "gomp_spincount": os.environ.get("GOMP_SPINCOUNT", "(default)"),
    }
    for name in names:
        report["configs"][name] = bench_config(name, args.repeats, args.warmup, args.batch, args.seed, not args.no_dp, dtypes,
                                               args.device, not args.no_graph, args.compile, not args.no_memory, args.threads)
    report["load_average_after"] = round(os.getloadavg()[0], 2)
    if args.json:
        print(json.dumps(report))
    else:
        for name, r in report["configs"].items():
            timed = ", ".join(f"{k} {r[k]['median_ms']} ms" for k in r if isinstance(r[k], dict) and "median_ms" in r[k])
            print(f"{name}: {timed}; ratios {r['ratios']}; per-expert params {r['parameters']['per_expert']:,}, "
                  f"max |Δa| loop/batched {r['max_abs_diff_actions']:.2e}")
            for dt, m in r.get("memory", {}).items():
                print(f"  {dt}: peak RSS {m['peak_rss_bytes'] / 2**20:.0f} MiB, weights {m['weights_bytes'] / 2**20:.0f} MiB "
                      f"(×{m['peak_rss_over_weights']}; above the process start ×{m['peak_rss_above_start_over_weights']})")
    return 0


if __name__ == "__main__":
    # `python -m mof_core.bench.policy --memory-probe CKPT DTYPE DEVICE THREADS SEED`: the fresh
    # process of the peak-RSS measurement (one JSON line on stdout)
    if len(sys.argv) == 7 and sys.argv[1] == "--memory-probe":
        _, _, ckpt, dt, dev, th, sd = sys.argv
        print(json.dumps(memory_probe(ckpt, dt, dev, int(th), 2, int(sd))))
    else:
        print("usage: python -m mof_core.bench.policy --memory-probe CKPT DTYPE DEVICE THREADS SEED (use `mof bench policy`)",
              file=sys.stderr)
        sys.exit(2)
