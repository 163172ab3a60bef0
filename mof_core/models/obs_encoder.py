"""Observation encoder: shared visual features, proprioception re-expressed per expert (App. B.2).

For an observation window (B, T_obs, …) and experts m = 1..E the conditioning of expert m is

    c_m = [ v_1 … v_T | q_m,1 … q_m,T ] ∈ ℝ^{T_obs·(F_v + F_q)},

where v_s are the visual features of step s — one ResNet-18 per camera (not shared between
cameras) and the point-cloud branch, the same for every expert, computed once — and q_m,s is
the proprioception of step s expressed in expert m's proprioceptive frame
(`mof_core.frames.express_proprio`: left → left EE frame, right → right EE frame, base / base_rel /
rel_traj → base frame, unless overridden), flattened as poses [p, c¹, c²] (9 each), the gripper
state and joint positions. The frame is built from the newest step's EE poses; older steps are
first brought into the newest step's base frame with the odometry (``base_pose``), so a moving
base does not show up as arm motion.

Objects (``config.objects``): each expert m also sees every object k at the newest step N in its
own action frame, once per arm slot a (`mof_core.frames.express_objects`),

    ᵐT_k,a = ᵐT_b[a] ᵇT_k,    u_m = [ ñ(ᵐT_k,a) ]_{a ∈ (left, right), k} ∈ ℝ^{2·K·9},

encoded like the actions, [p̃, c¹, c²] with the position normalized as the frame-exact normalizer
normalizes arm a's positions in frame m, p̃ = (p − o_{m,a}) / s_m (rotation columns as they are),
so the object and the arm targets share one scale per expert. u_m is appended once (not per
step): c_m = [ v_1 … v_T | q_m,1 … q_m,T | u_m ].

Inputs are checked: a missing or wrongly shaped key raises ValueError naming it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import nn

from mof_core.frames import express_objects, express_proprio, pose_to_vector
from mof_core.models.pointcloud import PointNetEncoder, sample_points
from mof_core.models.vision import (
    ResNet18Encoder,
    crop_images,
    load_torchvision_weights,
    resize_images,
    uint8_to_float,
)
from mof_core.normalizer import FrameNormalizer
from mof_core.policy.config import PolicyConfig

_POSE_KEYS = ("ee_left", "ee_right", "base_pose")
OBJECT_PREFIX = "objects/"
#: per object: one [p, c¹, c²] view per arm slot of the expert's frame.
OBJECT_FEATURES = 2 * 9


class ObservationEncoder(nn.Module):
    """Visual features (shared) and per-expert proprioception → per-expert conditioning vectors."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        self.n_obs_steps = config.n_obs_steps
        self.cameras = tuple(c.name for c in config.vision.cameras)
        self.image_encoders = nn.ModuleDict(
            {c.name: ResNet18Encoder(config.vision.feature_dim, config.vision.num_keypoints) for c in config.vision.cameras}
        )
        self.weight_report: dict[str, dict[str, list[str]]] = {}
        if config.vision.pretrained_path:
            for name, enc in self.image_encoders.items():
                self.weight_report[name] = load_torchvision_weights(enc.backbone, config.vision.pretrained_path)  # type: ignore[arg-type]
        pc = config.pointcloud
        self.point_encoder = PointNetEncoder(pc.feature_dim, pc.hidden) if pc.enabled else None
        self.visual_dim = len(self.cameras) * config.vision.feature_dim + (pc.feature_dim if pc.enabled else 0)
        widths = {"ee_left": 9, "ee_right": 9, "base_pose": 9, "gripper": config.gripper_obs_width,
                  "joint_pos": config.joint_pos_dim}
        self.proprio_widths = {k: widths[k] for k in config.lowdim_keys}
        self.proprio_dim = sum(self.proprio_widths.values())
        self.step_dim = self.visual_dim + self.proprio_dim
        self.objects = tuple(config.objects)
        self.object_dim = OBJECT_FEATURES * len(self.objects)
        self.cond_dim = self.n_obs_steps * self.step_dim + self.object_dim
        #: the policy's normalizer (`MoFPolicy.set_normalizer` sets it): object positions use its scales.
        self.normalizer: FrameNormalizer | None = None

    def set_trunk_dtype(self, dtype: torch.dtype) -> None:
        """Every camera's ResNet-18 trunk stored and run in `dtype` (`ResNet18Encoder.set_trunk_dtype`);
        the point-cloud encoder, the proprioception and the object features stay fp32."""
        for encoder in self.image_encoders.values():
            encoder.set_trunk_dtype(dtype)  # type: ignore[operator]

    # ------------------------------------------------------------------ validation
    def check_obs(self, obs: Mapping[str, torch.Tensor]) -> int:
        """Validate keys and shapes of an observation dict; returns the batch size."""
        t = self.n_obs_steps
        batch: int | None = None
        for key in self.config.obs_keys:
            if key not in obs:
                raise ValueError(f"observation is missing {key!r} (the policy uses {list(self.config.obs_keys)})")
            v = obs[key]
            if not isinstance(v, torch.Tensor):
                raise ValueError(f"observation {key!r} must be a torch tensor, got {type(v).__name__}")
            if key in _POSE_KEYS or key.startswith(OBJECT_PREFIX):
                tail: tuple[int, ...] = (4, 4)
            elif key.startswith("images/"):
                tail = (v.shape[-3], v.shape[-2], 3) if v.ndim == 5 else (-1,)
            elif key.startswith("points/"):
                tail = (v.shape[-2], 3) if v.ndim == 4 else (-1,)
            else:
                tail = (self.proprio_widths[key],)
            if v.ndim != 2 + len(tail) or tuple(v.shape[2:]) != tail or v.shape[1] != t:
                raise ValueError(f"observation {key!r} must have shape (B, {t}, {', '.join(map(str, tail))}), got {tuple(v.shape)}")
            if batch is None:
                batch = v.shape[0]
            elif v.shape[0] != batch:
                raise ValueError(f"observation {key!r} has batch {v.shape[0]}, others have {batch}")
            if v.dtype.is_floating_point and not bool(torch.isfinite(v).all()):
                raise ValueError(f"observation {key!r} contains NaN or inf")
        assert batch is not None
        return batch

    # ------------------------------------------------------------------ features
    def visual_features(self, obs: Mapping[str, torch.Tensor], generator: torch.Generator | None = None) -> torch.Tensor | None:
        """(B, T_obs, F_v) shared visual features, or None in the low-dimensional mode."""
        feats = []
        for cam in self.config.vision.cameras:
            imgs = obs[f"images/{cam.name}"]
            b, t = imgs.shape[:2]
            x = uint8_to_float(imgs.reshape(b * t, *imgs.shape[2:]))
            if cam.crop is not None:
                x = crop_images(x, cam.crop, random=self.training, generator=generator)
            if cam.resize is not None:
                x = resize_images(x, cam.resize)
            feats.append(self.image_encoders[cam.name](x).view(b, t, -1))
        if self.point_encoder is not None:
            pts = obs[f"points/{self.config.pointcloud.camera}"].to(torch.float32)
            b, t = pts.shape[:2]
            sampled = sample_points(pts.reshape(b * t, *pts.shape[2:]), self.config.pointcloud.n_points,
                                    random=self.training, generator=generator)
            feats.append(self.point_encoder(sampled).view(b, t, -1))
        return torch.cat(feats, dim=-1) if feats else None

    def proprio_frame(self, expert: str) -> str | None:
        return self.config.proprio_frame_override.get(expert)

    def proprioception(self, obs: Mapping[str, torch.Tensor], expert: str) -> torch.Tensor:
        """(B, T_obs, F_q): proprioception in `expert`'s proprioceptive frame."""
        keys = self.config.lowdim_keys
        ee_l = obs["ee_left"].to(torch.float32)
        ee_r = obs["ee_right"].to(torch.float32)
        # base_pose (odometry) aligns the history whenever present (obs_keys has it for T_obs > 1)
        expressed = express_proprio(
            expert, ee_l, ee_r,
            base_pose=obs["base_pose"].to(torch.float32) if "base_pose" in obs else None,
            proprio_frame=self.proprio_frame(expert),
        )
        parts = []
        for k in keys:
            if k in _POSE_KEYS:
                parts.append(pose_to_vector(expressed[k]))
            else:
                parts.append(obs[k].to(torch.float32))
        return torch.cat(parts, dim=-1)

    def object_features(self, obs: Mapping[str, torch.Tensor], expert: str) -> torch.Tensor:
        """(B, 2·K·9): the objects at the newest step in `expert`'s frame, per arm slot (module doc)."""
        if self.normalizer is None:
            raise ValueError("object features need the policy's normalizer: call policy.set_normalizer(normalizer) first")
        if expert not in self.normalizer.frames:
            raise ValueError(f"normalizer has no frame {expert!r} (fitted: {list(self.normalizer.frames)})")
        ee_l = obs["ee_left"][:, -1].to(torch.float32)
        ee_r = obs["ee_right"][:, -1].to(torch.float32)
        poses = torch.stack([obs[OBJECT_PREFIX + o][:, -1].to(torch.float32) for o in self.objects], dim=1)  # (B, K, 4, 4)
        seen = pose_to_vector(express_objects(expert, ee_l, ee_r, poses))  # (B, 2, K, 9)
        scale = float(self.normalizer.position_scale[expert])
        offset = torch.as_tensor(self.normalizer.position_offset[expert][:2], dtype=seen.dtype, device=seen.device)
        position = (seen[..., :3] - offset[None, :, None, :]) / scale
        return torch.cat([position, seen[..., 3:]], dim=-1).reshape(seen.shape[0], self.object_dim)

    def conditioning(
        self, obs: Mapping[str, torch.Tensor], frames: Sequence[str], generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """(len(frames), B, cond_dim): each frame's conditioning vector, visual features shared."""
        b = self.check_obs(obs)
        visual = self.visual_features(obs, generator)
        per_frame: dict[str, torch.Tensor] = {}
        out = []
        for f in frames:
            if f not in per_frame:
                q = self.proprioception(obs, f)
                step = q if visual is None else torch.cat([visual, q], dim=-1)
                flat = step.reshape(b, self.n_obs_steps * self.step_dim)
                if self.objects:
                    flat = torch.cat([flat, self.object_features(obs, f)], dim=-1)
                per_frame[f] = flat
            out.append(per_frame[f])
        return torch.stack(out)
