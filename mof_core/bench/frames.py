"""`mof bench frames`: the cost of MoF's frame changes next to one denoiser forward.

Per denoising step MoF takes the canonical noisy chunk into every expert's frame (𝒯) and the
experts' noise predictions back (𝐓⁻¹). This measures, for one chunk (batch 1, horizon 16 by
default) and the paper's 4 experts:

* ``per_step_normalized_us``: `NormalizedFrameOps.states_to_experts` + `noises_to_canonical`
  (the policy's hot path, validation off inside the loop),
* ``per_step_planned_us``: the same through `NormalizedFrameOps.plan` (maps precomputed once
  per chunk, one kernel call per direction),
* ``per_step_raw_us``: `transform_state` + `transform_noise` on unnormalized actions, and
  ``per_step_raw_validated_us`` the same with the API-edge validation on,
* ``per_chunk_setup_us``: building the 4 stacked canonical→expert transforms (once per chunk),

next to ``unet_forward_us``: one forward of `mof_core.models.unet1d.ConditionalUnet1D` in the
paper configuration (down dims 256/512/1024, kernel 5, step embedding 128) at the same batch and
horizon. ``ratio`` = per_step_normalized / unet_forward (the target is < 1 %).
``planned_vs_normalized_max_abs`` (the planned and the direct path on the same inputs) and
``round_trip_max_abs`` (each expert's state taken back to the canonical frame) check that the
timed paths compute the frame change they claim to.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from mof_core import frames as fr
from mof_core.action_space import ActionLayout
from mof_core.normalizer import FrameNormalizer, NormalizedFrameOps

LAYOUTS = {"20d": lambda: ActionLayout.bimanual(1), "30d": lambda: ActionLayout.bimanual(6), "23d": ActionLayout.real}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--horizon", type=int, default=16)
    parser.add_argument("--layout", choices=sorted(LAYOUTS), default="20d")
    parser.add_argument("--repeats", type=int, default=300, help="timed calls of the frame ops")
    parser.add_argument("--unet-repeats", type=int, default=20, help="timed denoiser forwards")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--cond-dim", type=int, default=2 * (3 * 64 + 29),
                        help="global conditioning width of the denoiser (obs features × n_obs)")
    # float32 only: the policy runs in float32 (and ConditionalUnet1D's step embedding is float32)
    parser.add_argument("--dtype", choices=("float32",), default="float32")
    parser.add_argument("--device", default="cpu", help="torch device (cuda timings synchronize per call)")


def _time_us(fn: Callable[[], object], repeats: int, warmup: int = 10, device: str = "cpu") -> tuple[float, float]:
    """(median, min) wall time of fn() in microseconds (synchronizing an accelerator per call)."""
    def sync() -> None:
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    for _ in range(warmup):
        fn()
    sync()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync()
        samples.append((time.perf_counter() - t0) * 1e6)
    return statistics.median(samples), min(samples)


def _random_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, :3] = Rotation.random(n, random_state=int(rng.integers(2**31))).as_matrix()
    P[:, :3, 3] = 0.3 * rng.normal(size=(n, 3)) + np.array([0.4, 0.0, 0.9])
    return P


def measure(args: argparse.Namespace) -> dict[str, object]:
    torch.set_num_threads(args.threads)
    dtype = getattr(torch, args.dtype)
    layout = LAYOUTS[args.layout]()
    rng = np.random.default_rng(0)
    B, H = args.batch, args.horizon
    experts = fr.PAPER_EXPERTS
    ee_l_np, ee_r_np = _random_poses(rng, B), _random_poses(rng, B)
    dev = torch.device(args.device)
    ee_l, ee_r = torch.tensor(ee_l_np, dtype=dtype, device=dev), torch.tensor(ee_r_np, dtype=dtype, device=dev)

    # a normalizer fitted on synthetic chunks (its values do not change the cost)
    n_fit = 64
    chunks = rng.normal(size=(n_fit, H, layout.dim)) * 0.2
    nz = FrameNormalizer.fit_from_chunks(layout, chunks, _random_poses(rng, n_fit), _random_poses(rng, n_fit), experts)
    ops = NormalizedFrameOps(nz, fr.PAPER_CANONICAL)

    x = torch.randn(B, H, layout.dim, dtype=dtype, device=dev)
    Ts = fr.stack_expert_transforms(fr.PAPER_CANONICAL, experts, ee_l, ee_r, layout)
    Ts_inv = fr.invert_transforms(Ts)
    eps_e = torch.randn(len(experts), B, H, layout.dim, dtype=dtype, device=dev)

    def normalized_step() -> object:
        xe = ops.states_to_experts(x, Ts, experts, validate=False)
        return xe, ops.noises_to_canonical(eps_e, Ts, experts, validate=False)

    plan = ops.plan(Ts, experts)

    def planned_step() -> object:
        return plan.states_to_experts(x), plan.noises_to_canonical(eps_e)

    def raw_step() -> object:
        xe = fr.transform_state(x, Ts, layout, validate=False)
        return xe, fr.transform_noise(eps_e, Ts_inv, layout, validate=False)

    def raw_step_validated() -> object:
        xe = fr.transform_state(x, Ts, layout)
        return xe, fr.transform_noise(eps_e, Ts_inv, layout)

    def setup() -> object:
        return fr.stack_expert_transforms(fr.PAPER_CANONICAL, experts, ee_l, ee_r, layout)

    with torch.no_grad():
        d = args.device
        norm_med, norm_min = _time_us(normalized_step, args.repeats, device=d)
        plan_med, plan_min = _time_us(planned_step, args.repeats, device=d)
        raw_med, raw_min = _time_us(raw_step, args.repeats, device=d)
        val_med, _ = _time_us(raw_step_validated, args.repeats, device=d)
        setup_med, _ = _time_us(setup, max(args.repeats // 3, 10), device=d)
        # the two timed hot paths must compute the same thing, or their times say nothing
        xe_norm = ops.states_to_experts(x, Ts, experts, validate=False)
        eps_norm = ops.noises_to_canonical(eps_e, Ts, experts, validate=False)
        xe_plan, eps_plan = plan.states_to_experts(x), plan.noises_to_canonical(eps_e)
        planned_diff = max(float((xe_norm - xe_plan).abs().max()), float((eps_norm - eps_plan).abs().max()))
        # and the 𝒯 of a step must be undone by the 𝐓⁻¹ of the next (the map is a change of frame)
        round_trip = ops.states_to_canonical(xe_norm, Ts, experts, validate=False)
        round_trip_diff = float((round_trip - x.expand_as(round_trip)).abs().max())

    from mof_core.models.unet1d import ConditionalUnet1D

    unet = ConditionalUnet1D(input_dim=layout.dim, global_cond_dim=args.cond_dim).to(dev, dtype).eval()
    n_params = sum(p.numel() for p in unet.parameters())
    cond = torch.randn(B, args.cond_dim, dtype=dtype, device=dev)
    with torch.no_grad():
        unet_med, unet_min = _time_us(lambda: unet(x, 10, cond), args.unet_repeats, warmup=3, device=args.device)

    ratio = norm_med / unet_med
    return {
        "benchmark": "frames",
        "device": str(dev),
        "threads": args.threads,
        "dtype": args.dtype,
        "layout": args.layout,
        "batch": B,
        "horizon": H,
        "experts": list(experts),
        "canonical": fr.PAPER_CANONICAL,
        "per_step_normalized_us": round(norm_med, 2),
        "per_step_normalized_min_us": round(norm_min, 2),
        "per_step_planned_us": round(plan_med, 2),
        "per_step_planned_min_us": round(plan_min, 2),
        "per_step_raw_us": round(raw_med, 2),
        "per_step_raw_min_us": round(raw_min, 2),
        "per_step_raw_validated_us": round(val_med, 2),
        "per_chunk_setup_us": round(setup_med, 2),
        "unet_forward_us": round(unet_med, 1),
        "unet_forward_min_us": round(unet_min, 1),
        "unet_params": n_params,
        "unet_cond_dim": args.cond_dim,
        "ratio": round(ratio, 5),
        "ratio_percent": round(100 * ratio, 3),
        "ratio_planned_percent": round(100 * plan_med / unet_med, 3),
        "planned_vs_normalized_max_abs": planned_diff,
        "round_trip_max_abs": round_trip_diff,
        "under_1_percent": bool(ratio < 0.01),
    }


def run(args: argparse.Namespace) -> int:
    result = measure(args)
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:28s} {v}")
    return 0
