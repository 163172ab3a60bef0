"""The whole DDIM sampling loop of a chunk as one static-shape function, and its CUDA graph.

`sample_static` is `MoFPolicy.predict_action`'s sampling loop written for capture: every shape
is fixed by the config and the batch, no value leaves the device, no Python branch depends on a
tensor, and the scheduler update is DDIM (η = 0) over a precomputed table (`DDIMTable`)
instead of diffusers' ``scheduler.step`` (which indexes its CPU tables with the step):

    â_i = ᾱ_{k_i},  â'_i = ᾱ_{k_i − K/S} (ᾱ_final = 1 past the end),
    x̂₀ = (x − √(1−â_i) ε̂) / √â_i   (ε-prediction; x̂₀ = ε̂ for sample-prediction),
    x̂₀ ← clip(x̂₀, ±r) if clip_sample,   x ← √â'_i x̂₀ + √(1−â'_i) ε̂_eff,

with ε̂_eff = ε̂ (ε-prediction) or (x − √â_i x̂₀)/√(1−â_i) (sample-prediction), the same fp32
operations in the same order as diffusers, so on the CPU the result equals the normal path
bitwise (tests). Inside: the FiLM / adaLN table of all steps, the router, the frame maps of every
step (ᵐ𝒯_c, ᶜ𝐓_m) and the fusion. Outside (once per chunk, before): the observation encoding,
the frame plan and the initial noise; after: unnormalizing and the map back to the base frame.

`GraphSampler` runs it: on CUDA it captures the function once as a CUDA graph (static input
buffers, first call warms up on a side stream and captures; later calls copy the inputs in and
replay), optionally through ``torch.compile``; off CUDA it calls the function eagerly (the same
code the graph would hold, which is how the CPU tests check it).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any

import torch

from mof_core.diffusion import inference_timesteps
from mof_core.frames import invert_transforms, transform_state
from mof_core.normalizer import ExpertFramePlan
from mof_core.policy.outputs import PolicyOutput

if TYPE_CHECKING:
    from mof_core.policy.mof import MoFPolicy


@dataclass
class DDIMTable:
    """Per inference step i: the timestep k_i and the scalars of the DDIM update (S,) on the device."""

    timesteps: torch.Tensor
    sqrt_alpha: torch.Tensor
    sqrt_one_minus_alpha: torch.Tensor
    sqrt_alpha_prev: torch.Tensor
    sqrt_one_minus_alpha_prev: torch.Tensor
    prediction_type: str
    clip_range: float | None


def ddim_table(policy: MoFPolicy, device: torch.device | str) -> DDIMTable:
    """The DDIM table of the policy's scheduler (fp32 scalars computed exactly as diffusers does)."""
    sch = policy.scheduler
    n = policy.config.scheduler.num_inference_steps
    ts = inference_timesteps(sch, n, "cpu")
    cfg: Any = sch.config
    if cfg.prediction_type not in ("epsilon", "sample"):
        raise ValueError(f"static sampling supports prediction_type epsilon or sample, got {cfg.prediction_type!r}")
    if cfg.thresholding:
        raise ValueError("static sampling does not support dynamic thresholding")
    step = cfg.num_train_timesteps // n
    rows: dict[str, list[torch.Tensor]] = {"a": [], "b": [], "ap": [], "bp": []}
    for k in ts.tolist():
        a_t = sch.alphas_cumprod[k]
        a_prev = sch.alphas_cumprod[k - step] if k - step >= 0 else sch.final_alpha_cumprod
        rows["a"].append(a_t ** 0.5)
        rows["b"].append((1 - a_t) ** 0.5)
        rows["ap"].append(a_prev ** 0.5)
        rows["bp"].append((1 - a_prev) ** 0.5)
    dev = torch.device(device)
    return DDIMTable(
        timesteps=ts.to(dev), sqrt_alpha=torch.stack(rows["a"]).to(dev), sqrt_one_minus_alpha=torch.stack(rows["b"]).to(dev),
        sqrt_alpha_prev=torch.stack(rows["ap"]).to(dev), sqrt_one_minus_alpha_prev=torch.stack(rows["bp"]).to(dev),
        prediction_type=cfg.prediction_type, clip_range=float(cfg.clip_sample_range) if cfg.clip_sample else None,
    )


def ddim_step(x: torch.Tensor, eps: torch.Tensor, table: DDIMTable, i: int) -> torch.Tensor:
    """One DDIM (η = 0) update x_{k_i} → x_{k_{i+1}} (see the module docstring)."""
    a, b = table.sqrt_alpha[i], table.sqrt_one_minus_alpha[i]
    if table.prediction_type == "epsilon":
        x0 = (x - b * eps) / a
        pred_eps = eps
    else:
        x0 = eps
        pred_eps = (x - a * x0) / b
    if table.clip_range is not None:
        x0 = x0.clamp(-table.clip_range, table.clip_range)
    return table.sqrt_alpha_prev[i] * x0 + table.sqrt_one_minus_alpha_prev[i] * pred_eps


def sample_static(
    policy: MoFPolicy, x: torch.Tensor, cond: torch.Tensor, router_cond: torch.Tensor | None, plan: ExpertFramePlan,
    table: DDIMTable,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(x̃₀ (B, H, D) normalized canonical, weights (B, S, E)) from the initial noise x (B, H, D),
    the experts' conditioning (E, B, G), the router's (B, G) or None and the chunk's frame plan.
    The experts run stacked (`MoFPolicy.stacked_experts`), in their stored dtype (fp32 / bf16)."""
    ex = policy.stacked_experts()
    film = ex.film_table(table.timesteps, cond)
    like = cond[0]
    weights = []
    for i in range(table.timesteps.shape[0]):
        k = table.timesteps[i]
        eps_m = ex.forward(policy._expert_inputs(x, plan), film[:, i])
        w = policy._weights(router_cond, k, like)
        eps = torch.einsum("be,ebhd->bhd", w, policy.expert_noises_to_canonical(eps_m, plan))
        x = ddim_step(x, eps, table, i)
        weights.append(w)
    return x, torch.stack(weights, dim=1)


def _plan_tensors(plan: ExpertFramePlan) -> list[torch.Tensor]:
    out: list[torch.Tensor] = []
    for f in fields(plan):
        v = getattr(plan, f.name)
        if isinstance(v, tuple):
            out += [t for t in v if isinstance(t, torch.Tensor)]
    return out


class GraphSampler:
    """``predict_action`` for a fixed batch size with the sampling loop as one CUDA graph.

    ``GraphSampler(policy, compile=False)(obs, generator)`` → `PolicyOutput`, the same as
    ``policy.predict_action(obs, generator, execution="batched")`` (tests, on the CPU). The graph
    is captured on the first CUDA call for that call's shapes; a call with other shapes raises.
    """

    def __init__(self, policy: MoFPolicy, compile: bool = False, use_graph: bool = True) -> None:
        self.policy = policy
        fn: Callable[..., tuple[torch.Tensor, torch.Tensor]] = sample_static
        self.fn = torch.compile(fn, dynamic=False) if compile else fn
        self.use_graph = use_graph
        self._graph: Any = None
        self._static: dict[str, Any] = {}
        self._table: DDIMTable | None = None

    def _inputs(self, obs: Mapping[str, torch.Tensor], generator: torch.Generator | None) -> dict[str, Any]:
        p = self.policy
        ops = p._require_ops()
        cond, router_cond, reported = p.conditioning(obs)
        T_experts, T_canonical = p._frames_of(obs)
        plan = ops.plan(T_experts, p.frames)
        shape = (cond.shape[1], p.config.horizon, p.layout.dim)
        x = torch.randn(shape, generator=generator, dtype=torch.float32, device="cpu").to(cond.device)
        return {"x": x, "cond": cond, "router_cond": router_cond, "plan": plan, "reported": reported, "T_canonical": T_canonical}

    def _run(self, inp: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
        device = inp["cond"].device
        if self._table is None:
            self._table = ddim_table(self.policy, device)
        table = self._table
        if device.type != "cuda" or not self.use_graph:
            return self.fn(self.policy, inp["x"], inp["cond"], inp["router_cond"], inp["plan"], table)
        if self._graph is None:
            self._capture(inp, table)
        st = self._static
        if st["x"].shape != inp["x"].shape or st["cond"].shape != inp["cond"].shape:
            raise ValueError(f"GraphSampler was captured for state {tuple(st['x'].shape)} / conditioning "
                             f"{tuple(st['cond'].shape)}, got {tuple(inp['x'].shape)} / {tuple(inp['cond'].shape)}")
        st["x"].copy_(inp["x"])
        st["cond"].copy_(inp["cond"])
        if st["router_cond"] is not None:
            st["router_cond"].copy_(inp["router_cond"])
        for dst, src in zip(_plan_tensors(st["plan"]), _plan_tensors(inp["plan"])):
            dst.copy_(src)
        self._graph.replay()
        return st["out"][0].clone(), st["out"][1].clone()

    def _capture(self, inp: dict[str, Any], table: DDIMTable) -> None:
        st = self._static
        st["x"], st["cond"] = inp["x"].clone(), inp["cond"].clone()
        st["router_cond"] = None if inp["router_cond"] is None else inp["router_cond"].clone()
        plan: ExpertFramePlan = inp["plan"]
        copied: dict[str, Any] = {}
        for f in fields(plan):
            v = getattr(plan, f.name)
            copied[f.name] = tuple(t.clone() if isinstance(t, torch.Tensor) else t for t in v) if isinstance(v, tuple) else v
        st["plan"] = type(plan)(**copied)

        def call() -> tuple[torch.Tensor, torch.Tensor]:
            return self.fn(self.policy, st["x"], st["cond"], st["router_cond"], st["plan"], table)

        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):  # warm-up: builds the stacked weights, compiles, autotunes
            for _ in range(2):
                call()
        torch.cuda.current_stream().wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            st["out"] = call()
        self._graph = graph

    def __call__(self, obs: Mapping[str, torch.Tensor], generator: torch.Generator | None = None) -> PolicyOutput:
        p = self.policy
        p.eval()
        with torch.no_grad():
            inp = self._inputs(obs, generator)
            x0, w = self._run(inp)
            x = p._normalizer.unnormalize(x0, p.canonical, validate=False)  # type: ignore[union-attr]
            actions = transform_state(x, invert_transforms(inp["T_canonical"]), p.layout, validate=False)
            b, n_steps = x0.shape[0], w.shape[1]
            reported = inp["reported"]
            weights = w if reported is None else reported[:, None].expand(b, n_steps, reported.shape[-1])
        return PolicyOutput(actions=actions, router_weights=weights.contiguous(), expert_names=p.reported_names, mode=p.mode)
