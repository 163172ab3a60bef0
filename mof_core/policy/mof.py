"""The Mixture of Frames policy (Sec. 3.2-3.3, App. B): frame experts fused at every DDIM step.

State. The scheduler state x_c lives in the *normalized canonical frame* (`FrameNormalizer`).
For a window of observations the transforms ᵐT_c of every expert are built from the newest
step's EE poses (`stack_expert_transforms`), and `NormalizedFrameOps` gives the exact maps

    x̃_m = N_m ∘ ᵐ𝒯_c ∘ N_c⁻¹ (x̃_c)       (affine),     ε̃_c = ᶜ𝐓_m ε̃_m   (linear)

between normalized canonical and expert frames. Per step (eq. 1)

    ε̂_c = Σ_m w_m · ᶜ𝐓_m( ε_m(x̃_m, o_m; k) ),     w = router(c, k) | 1/E,

where o_m is the expert's conditioning (shared visual features, proprioception in its frame).

Loss (eq. 2 and App. B.3), with x̃_c = normalized canonical clean chunk, ε_c ~ N(0, I), k ~ U:

    L_mix = ‖ε_c − ε̂_c‖² (mean),   L_aux = Σ_m ‖ᵐ𝐓_c ε_c − ε_m(ᵐ𝒯_c x_k, o_m; k)‖² (mean each),
    L = L_mix + λ_aux L_aux.

``aux_reduction="mean"`` replaces Σ_m by (1/E) Σ_m (the authors' code; the paper's formula is
the sum, the default).

Ablation ``ortho_projection`` (`mof_core.policy.config`), for every expert whose frame differs
from the canonical one; the canonical expert needs no frame change and is never projected, so a
router can escape the ablation by weighing it alone (App. E). With P = Gram-Schmidt of every
arm's (c¹, c²) (`mof_core.frames.project_rotation_columns`, columns, positions and grippers kept):

    gram_schmidt (the authors'):  x̃_m = ᵐ𝒯_c(P(x̃_c)),   ε̂_c = Σ_m w_m ᶜ𝐓_m(P(ε_m))
    svd_state:                    x̃_m = ᵐ𝒯_c(P_svd(x̃_c)), noise predictions as they are

The auxiliary loss compares ε_m in its own frame (no frame change, so unprojected). Under
``gram_schmidt`` even a perfect expert's prediction ᵐ𝐓_c ε_c no longer maps back to ε_c: its
rotation columns come back as an orthonormal pair.

Experts run either stacked (`mof_core.models.batched`: one computation for all experts of a
step, FiLM / adaLN modulations for all steps of a chunk at once) or as the reference loop; both
give the same result.
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal, get_args

import torch
import torch.nn.functional as F
from torch import nn

from mof_core.action_space import ActionLayout
from mof_core.diffusion import fused_sample, inference_timesteps, make_scheduler, sample_training_noise
from mof_core.frames import (
    frame_transforms,
    invert_transforms,
    project_rotation_columns,
    stack_expert_transforms,
    transform_state,
)
from mof_core.models import skinny_gemm
from mof_core.models.batched import StackedDiT, StackedUnet1D, loop_unet
from mof_core.models.dit import DiTDenoiser
from mof_core.models.grouped import grouped_unet
from mof_core.models.obs_encoder import ObservationEncoder
from mof_core.models.router import FrameRouter, uniform_weights
from mof_core.models.unet1d import ConditionalUnet1D
from mof_core.normalizer import ExpertFramePlan, FrameNormalizer, NormalizedFrameOps
from mof_core.policy.config import PolicyConfig
from mof_core.policy.outputs import PolicyOutput

#: how the frame experts run: stacked into one batched computation (inference: the skinny
#: products of batch 1), one after another, or as grouped convolutions (training batches, U-Net
#: experts: `mof_core.models.grouped`)
Execution = Literal["batched", "loop", "grouped"]
EXECUTIONS: tuple[Execution, ...] = get_args(Execution)


@dataclass
class DenoisingTerms:
    """What one training-style noising gives (`MoFPolicy.denoising_terms`), normalized units:
    eps (B, H, D) the canonical noise, k (B,) the steps, expert_noise (E, B, H, D) every expert's
    prediction in its frame, expert_noise_canonical the same mapped to the canonical frame
    (`MoFPolicy.expert_noises_to_canonical`),
    weights (B, E), fused (B, H, D) = Σ_e w_e expert_noise_canonical[e]; `expert_targets()`
    (E, B, H, D) the canonical noise in every expert's frame (the auxiliary targets: computed
    only when asked, so a loss without the auxiliary term does not pay for them)."""

    eps: torch.Tensor
    k: torch.Tensor
    expert_noise: torch.Tensor
    expert_noise_canonical: torch.Tensor
    weights: torch.Tensor
    fused: torch.Tensor
    plan: ExpertFramePlan

    def expert_targets(self) -> torch.Tensor:
        return self.plan.noises_to_experts(self.eps)


def unique_expert_names(frames: tuple[str, ...]) -> tuple[str, ...]:
    """Frame names, numbered (``base_rel#0`` …) where a frame repeats (same-frame ensemble)."""
    if len(set(frames)) == len(frames):
        return frames
    return tuple(f"{f}#{i}" for i, f in enumerate(frames))


class MoFPolicy(nn.Module):
    """MoF (router or uniform weights) and, with one expert, single-frame Diffusion Policy."""

    def __init__(self, config: PolicyConfig, expert_device: torch.device | str | None = None) -> None:
        """`expert_device` ``"meta"``: the frame experts are built without storage, for a loader that
        allocates them once, stacked, in the inference dtype (`mof_core.policy.inference`)."""
        super().__init__()
        self.config = config
        self.layout: ActionLayout = config.action_layout
        self.frames: tuple[str, ...] = config.experts
        self.canonical = config.canonical
        self.obs_encoder = ObservationEncoder(config)
        cond_dim = self.obs_encoder.cond_dim
        with torch.device(expert_device) if expert_device is not None else contextlib.nullcontext():
            self.denoisers = nn.ModuleList([self._make_denoiser(cond_dim) for _ in self.frames])
        self.router: FrameRouter | None = None
        if config.has_router:
            step_dim = config.unet.step_embed_dim if config.denoiser == "unet" else config.dit.step_embed_dim
            self.router = FrameRouter(cond_dim, len(self.frames), config.router_hidden, config.router_layers, step_dim)
        self.scheduler = make_scheduler(config.scheduler)
        self._normalizer: FrameNormalizer | None = None
        self._ops: NormalizedFrameOps | None = None
        self._stacked: StackedUnet1D | StackedDiT | None = None

    def _make_denoiser(self, cond_dim: int) -> nn.Module:
        c, d = self.config, self.layout.dim
        if c.denoiser == "unet":
            u = c.unet
            return ConditionalUnet1D(d, cond_dim, u.step_embed_dim, u.down_dims, u.kernel_size, u.n_groups, u.cond_predict_scale)
        t = c.dit
        return DiTDenoiser(d, cond_dim, c.horizon, t.d_model, t.n_layers, t.n_heads, t.mlp_ratio, t.step_embed_dim)

    # ------------------------------------------------------------------ public API
    @property
    def expert_names(self) -> tuple[str, ...]:
        return unique_expert_names(self.frames)

    @property
    def mode(self) -> str:
        return self.config.weighting

    @property
    def normalizer(self) -> FrameNormalizer | None:
        return self._normalizer

    def set_normalizer(self, normalizer: FrameNormalizer) -> None:
        """Use `normalizer` (fitted in at least ``config.frames_needed``); checked against the layout."""
        if not isinstance(normalizer, FrameNormalizer):
            raise ValueError(f"set_normalizer needs a FrameNormalizer, got {type(normalizer).__name__}")
        if normalizer.layout != self.layout:
            raise ValueError(f"normalizer layout {normalizer.layout.channel_names} differs from the policy's {self.layout.channel_names}")
        missing = [f for f in self.config.frames_needed if f not in normalizer.frames]
        if missing:
            raise ValueError(f"normalizer lacks frames {missing} (fitted: {list(normalizer.frames)}; policy needs {list(self.config.frames_needed)})")
        self._normalizer = normalizer
        self._ops = NormalizedFrameOps(normalizer, self.canonical)
        self.obs_encoder.normalizer = normalizer  # object positions are normalized with its scales

    def parameter_counts(self) -> dict[str, int]:
        """Parameters of the observation encoder, of one expert, of all experts and in total."""
        def n(m: nn.Module | None) -> int:
            return 0 if m is None else sum(p.numel() for p in m.parameters())

        return {"obs_encoder": n(self.obs_encoder), "per_expert": n(self.denoisers[0]), "experts": n(self.denoisers),
                "router": n(self.router), "total": n(self)}

    # ------------------------------------------------------------------ pieces
    def _require_ops(self) -> NormalizedFrameOps:
        if self._ops is None:
            raise ValueError("the policy has no normalizer: call policy.set_normalizer(normalizer) first")
        return self._ops

    def _frames_of(self, obs: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """(ᵐT_c stacked (E, B, n, 4, 4), ᶜT_b (B, n, 4, 4)) at the newest observation step."""
        ee_l = obs["ee_left"][:, -1].to(torch.float32)
        ee_r = obs["ee_right"][:, -1].to(torch.float32)
        T_experts = stack_expert_transforms(self.canonical, self.frames, ee_l, ee_r, self.layout)
        T_canonical = frame_transforms(self.canonical, ee_l, ee_r, self.layout, validate=False)
        return T_experts, T_canonical

    def conditioning(
        self, obs: Mapping[str, torch.Tensor], generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """(per-expert conditioning (E, B, G), router conditioning (B, G) or None, reported
        weights (B, K) or None). MoE-DP overrides this."""
        need_router = self.router is not None
        frames = (*self.frames, self.canonical) if need_router and self.canonical not in self.frames else self.frames
        cond = self.obs_encoder.conditioning(obs, frames, generator)
        if not need_router:
            return cond, None, None
        return cond[: len(self.frames)], cond[list(frames).index(self.canonical)], None

    def _weights(self, router_cond: torch.Tensor | None, k: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        b = like.shape[0]
        if self.router is not None:
            assert router_cond is not None
            return self.router(router_cond, k)
        return uniform_weights(b, len(self.frames), like)

    def _moved_experts(self, like: torch.Tensor) -> torch.Tensor:
        """(E, 1, 1, 1) bool: the experts whose frame differs from the canonical one."""
        moved = torch.tensor([f != self.canonical for f in self.frames])[:, None, None, None]
        return moved.to(like.device, non_blocking=True)

    def _expert_inputs(self, x: torch.Tensor, plan: ExpertFramePlan) -> torch.Tensor:
        """x̃_c (B, H, D) → every expert's normalized input (E, B, H, D)."""
        x_m = plan.states_to_experts(x)
        mode = self.config.ortho_projection
        if mode != "none":
            method = "gram_schmidt" if mode == "gram_schmidt" else "svd"
            projected = plan.states_to_experts(project_rotation_columns(x, self.layout, method))
            x_m = torch.where(self._moved_experts(x), projected, x_m)
        return x_m

    def expert_noises_to_canonical(self, eps_m: torch.Tensor, plan: ExpertFramePlan) -> torch.Tensor:
        """ε_m (E, B, H, D) in every expert's normalized frame → ᶜ𝐓_m ε_m in the canonical one;
        under ``ortho_projection="gram_schmidt"`` the moved experts' predictions are
        Gram-Schmidt-projected first (module docstring)."""
        if self.config.ortho_projection == "gram_schmidt":
            projected = project_rotation_columns(eps_m, self.layout, "gram_schmidt")
            eps_m = torch.where(self._moved_experts(eps_m), projected, eps_m)
        return plan.noises_to_canonical(eps_m)

    def _executor(self) -> StackedUnet1D | StackedDiT:
        if self._stacked is None or self._stacked.experts != list(self.denoisers):
            experts = list(self.denoisers)
            dtype = None if self._stacked is None else self._stacked.dtype
            self._stacked = StackedUnet1D(experts, dtype) if self.config.denoiser == "unet" else StackedDiT(experts, dtype)  # type: ignore[arg-type]
        return self._stacked

    def stacked_experts(self) -> StackedUnet1D | StackedDiT:
        """The batched executor of the frame experts; its stacked tensors are the experts' weights
        once it ran without autograd (`mof_core.models.batched`: one copy of the weights)."""
        return self._executor()

    @property
    def expert_dtype(self) -> torch.dtype:
        """The dtype the frame experts' weights are stored in (fp32, or bf16 for inference)."""
        return next(self.denoisers[0].parameters()).dtype

    def set_inference_dtype(self, dtype: torch.dtype, device: torch.device | str = "cpu",
                            trunk_dtype: torch.dtype | None = None) -> None:
        """Store the frame experts' weights once, stacked, in `dtype` (``torch.bfloat16`` or
        ``torch.float32``), and the cameras' ResNet-18 trunks in `trunk_dtype`; the rest of the
        observation encoder (spatial softmax, projections, proprioception, objects) and the
        router stay fp32.

        ``trunk_dtype=None`` picks it: `dtype`, except bf16 on a CPU without bf16 arithmetic
        (`mof_core.models.skinny_gemm.native_bf16`: no AVX512_BF16 / AMX), where the trunks stay
        fp32 because oneDNN emulates bf16 convolutions there. Measured, the paper config's three
        trunks (two 84×84 frames each), 1 thread: with native bf16 134 → 72 ms a chunk; on an
        Ice Lake without it 67–73 ms in fp32 against 107 ms in bf16.

        Where the casts are in bf16 (everything else is fp32): the experts' products round their
        input to bf16 and return fp32 (`mof_core.models.skinny_gemm.batched_linear`, the batched
        path) or run under bf16 autocast with the result cast back (`loop_unet`, the loop path).
        The denoising state x, the scheduler update, the frame maps ᵐ𝒯_c / ᶜ𝐓_m (the plan is
        built from the fp32 EE poses), the fusion Σ w_m ε_m and the unnormalization stay fp32, so
        the frame change is exactly the fp32 one. Inference only: training needs fp32 weights
        (``set_inference_dtype(torch.float32)`` converts back)."""
        if dtype not in (torch.float32, torch.bfloat16):
            raise ValueError(f"inference dtype must be torch.float32 or torch.bfloat16, got {dtype}")
        if trunk_dtype is None:
            emulated = dtype == torch.bfloat16 and torch.device(device).type == "cpu" and not skinny_gemm.native_bf16()
            trunk_dtype = torch.float32 if emulated else dtype
        self._executor().bind(dtype, device)
        self.obs_encoder.set_trunk_dtype(trunk_dtype)

    def expert_predictions(
        self, x_m: torch.Tensor, k: torch.Tensor, cond: torch.Tensor, execution: Execution | None = None
    ) -> torch.Tensor:
        """ε_m (E, B, H, D) for inputs (E, B, H, D), steps k (scalar or (B,)), cond (E, B, G)."""
        execution = execution or ("batched" if self.config.batched_experts else "loop")
        if execution not in EXECUTIONS:
            raise ValueError(f"execution must be one of {EXECUTIONS}, got {execution!r}")
        if execution == "loop" or len(self.frames) == 1:
            return loop_unet(list(self.denoisers), x_m, k, cond)
        if execution == "grouped":
            if self.config.denoiser != "unet":
                raise ValueError(f"execution 'grouped' runs U-Net experts; this policy's are {self.config.denoiser!r}")
            return grouped_unet(list(self.denoisers), x_m, k, cond)
        return self._executor()(x_m, k, cond)

    def training_execution(self) -> Execution:
        """How training runs the experts: grouped convolutions for U-Net experts (the loop's
        forward + backward took ~18 % longer at the `lowdim` training shape), the loop for DiT
        experts (stacking the weights every step measured slower than the loop there)."""
        return "grouped" if self.config.denoiser == "unet" and len(self.frames) > 1 else "loop"

    # ------------------------------------------------------------------ training
    def _check_action(self, action: Any, batch: int) -> torch.Tensor:
        shape = (batch, self.config.horizon, self.layout.dim)
        if not isinstance(action, torch.Tensor) or tuple(action.shape) != shape:
            got = tuple(action.shape) if isinstance(action, torch.Tensor) else type(action).__name__
            raise ValueError(f"batch['action'] must be a tensor of shape {shape}, got {got}")
        action = action.to(torch.float32)
        if not bool(torch.isfinite(action).all()):
            raise ValueError("batch['action'] contains NaN or inf")
        return action

    def denoising_terms(
        self, batch: Mapping[str, torch.Tensor], generator: torch.Generator | None = None, execution: Execution | None = None
    ) -> DenoisingTerms:
        """One training-style noising of a batch (x0 in the canonical frame, ε ~ N(0, I), k ~ U)
        and every prediction the losses compare: what `compute_loss` and the per-expert error
        analysis (`mof_core.analysis.expert_errors`) both read."""
        ops = self._require_ops()
        if "action" not in batch:
            raise ValueError("batch has no 'action'")
        obs = {k: batch[k] for k in self.config.obs_keys if k in batch}
        cond, router_cond, _ = self.conditioning(obs, generator)  # validates obs
        action = self._check_action(batch["action"], cond.shape[1])
        T_experts, T_canonical = self._frames_of(obs)
        plan = ops.plan(T_experts, self.frames)
        x0 = self._normalizer.normalize(transform_state(action, T_canonical, self.layout, validate=False), self.canonical, validate=False)  # type: ignore[union-attr]
        x_k, eps, k = sample_training_noise(self.scheduler, x0, generator)
        eps_m = self.expert_predictions(self._expert_inputs(x_k, plan), k, cond, execution or self.training_execution())
        eps_c = self.expert_noises_to_canonical(eps_m, plan)
        w = self._weights(router_cond, k, x0)
        fused = torch.einsum("be,ebhd->bhd", w, eps_c)
        return DenoisingTerms(eps=eps, k=k, expert_noise=eps_m, expert_noise_canonical=eps_c, weights=w, fused=fused,
                              plan=plan)

    def compute_loss(
        self, batch: Mapping[str, torch.Tensor], generator: torch.Generator | None = None, execution: Execution | None = None
    ) -> dict[str, torch.Tensor]:
        """{loss, loss_mix, loss_aux} for a batch of observation windows and raw base-frame chunks.

        The experts run as `training_execution` unless told otherwise: with a training batch the
        products are no longer skinny, and stacking the weights every step measured slower than
        the loop (small preset, batch 64: 0.66 s vs 0.52 s per step); grouped convolutions are
        faster than both for U-Net experts."""
        t = self.denoising_terms(batch, generator, execution)
        loss_mix = F.mse_loss(t.fused, t.eps)
        if self.config.lambda_aux > 0:
            per_expert = ((t.expert_noise - t.expert_targets()) ** 2).mean(dim=(1, 2, 3))
            loss_aux = per_expert.sum() if self.config.aux_reduction == "sum" else per_expert.mean()
        else:
            loss_aux = torch.zeros((), device=t.eps.device)
        return {"loss": loss_mix + self.config.lambda_aux * loss_aux, "loss_mix": loss_mix, "loss_aux": loss_aux}

    # ------------------------------------------------------------------ inference
    def predict_action(
        self, obs: Mapping[str, torch.Tensor], generator: torch.Generator | None = None, execution: Execution | None = None
    ) -> PolicyOutput:
        """Sample one action chunk per observation window (see `PolicyOutput`).

        Inference preprocessing (centre crops, strided point sampling) is used whatever the
        module's train/eval mode; `generator` seeds the initial noise."""
        ops = self._require_ops()
        was_training = self.training
        # Already all in eval mode (a loaded policy): nothing to switch. Switching every module
        # there and back cost ~4 ms a chunk (the main job's policy: 623 modules).
        if not was_training and not any(m.training for m in self.modules()):
            with torch.no_grad():
                return self._predict(obs, ops, generator, execution)
        self.eval()
        try:
            with torch.no_grad():
                return self._predict(obs, ops, generator, execution)
        finally:
            self.train(was_training)

    def _predict(
        self, obs: Mapping[str, torch.Tensor], ops: NormalizedFrameOps, generator: torch.Generator | None, execution: Execution | None
    ) -> PolicyOutput:
        cond, router_cond, reported = self.conditioning(obs)
        b = cond.shape[1]
        T_experts, T_canonical = self._frames_of(obs)
        plan = ops.plan(T_experts, self.frames)
        n_steps = self.config.scheduler.num_inference_steps
        timesteps = inference_timesteps(self.scheduler, n_steps, cond.device)
        execution = execution or ("batched" if self.config.batched_experts else "loop")
        # batched: also for one expert (single-frame DP), so MoF and DP run the same kernels
        ex = self._executor() if execution == "batched" else None
        film = ex.film_table(timesteps, cond) if ex is not None else None
        like = cond[0]

        def predictor(x: torch.Tensor, i: int, k: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            x_m = self._expert_inputs(x, plan)
            if film is not None:
                assert ex is not None
                eps_m = ex.forward(x_m, film[:, i])
            else:
                eps_m = self.expert_predictions(x_m, k, cond, execution)
            eps_c = self.expert_noises_to_canonical(eps_m, plan)
            w = self._weights(router_cond, k, like)
            return torch.einsum("be,ebhd->bhd", w, eps_c), w

        with ex.pinned() if ex is not None else contextlib.nullcontext():
            result = fused_sample(self.scheduler, predictor, (b, self.config.horizon, self.layout.dim), n_steps,
                                  generator=generator, device=cond.device, timesteps=timesteps)
        x = self._normalizer.unnormalize(result.x0, self.canonical, validate=False)  # type: ignore[union-attr]
        actions = transform_state(x, invert_transforms(T_canonical), self.layout, validate=False)
        weights = result.weights if reported is None else reported[:, None].expand(b, n_steps, reported.shape[-1])
        return PolicyOutput(actions=actions, router_weights=weights.contiguous(), expert_names=self.reported_names, mode=self.mode)

    @property
    def reported_names(self) -> tuple[str, ...]:
        """Names of the columns of PolicyOutput.router_weights."""
        return self.expert_names
