"""Typed policy configuration: MoF, its baselines and ablations as switches of one dataclass.

One `PolicyConfig` describes every policy of the paper's comparison (Sec. 4, App. B.4, C.3):

| policy                   | method   | experts                        | weighting |
| ---                      | ---      | ---                            | ---       |
| MoF-MoE (paper)          | mof      | base_rel, left, right, rel_traj| router    |
| MoF-Ensemble             | mof      | the same                       | uniform   |
| single-frame DP in f     | dp       | (f,)                           | single    |
| DP in the base frame     | dp       | (base,)                        | single    |
| same-frame ensemble      | mof      | (f, f, f, f)                   | uniform   |
| MoE-DP                   | moe_dp   | (f,), ``moe_experts`` cond. MoE| router    |

Ablations: ``canonical`` (which frame holds the scheduler state), leaving an expert out
(shorter ``experts``), ``lambda_aux = 0`` (no auxiliary loss), ``ortho_projection`` (project
noisy rotation columns onto SO(3) around a frame change, `ORTHO_PROJECTIONS`). `with_variant`
builds them by name.

``ortho_projection`` (Table 3 "w/ Ortho Proj"; what each expert whose frame differs from the
canonical one gets, `mof_core.policy.mof`):

| value            | noisy state before ᵐ𝒯_c      | expert's noise prediction before ᶜ𝐓_m |
| ---              | ---                          | ---                                    |
| ``none``         | as it is (MoF)               | as it is (MoF)                         |
| ``gram_schmidt`` | Gram-Schmidt of (c¹, c²)     | Gram-Schmidt of (c¹, c²)               |
| ``svd_state``    | SVD projection of (c¹, c²)   | as it is                               |

``gram_schmidt`` is the ablation as the paper's authors implemented it and what the
``ortho_proj`` variant selects; ``svd_state`` is this project's earlier, milder version (the
state only, Frobenius-nearest pair). A boolean, as configs and checkpoints written before the
field became a string store it, reads as what it meant then: False → ``none``, True →
``svd_state``.

``aux_reduction`` combines the per-expert auxiliary losses: ``sum`` (App. B.3's formula, the
default, what this project's experiments use) or ``mean`` (the authors' code: the sum divided by
the number of experts, so at the same λ_aux their auxiliary term weighs 1/E of the paper's).

Presets (`preset`): ``small`` (low-dimensional, trains in minutes on 2 CPU cores), ``paper``
(App. C.3: 3 cameras at 84×84 cropped to 76, ResNet-18 GN + spatial softmax per camera, U-Net
[256, 512, 1024], step embedding 128, kernel 5, 8 groups, horizon 16, DDIM 50/16), ``real``
(App. D.2: DiT, 23-D layout with the look-at point, experts left/right/rel_traj with left as
canonical, rel_traj proprioception in the left frame, head 224 + wrists 96 + 512 head points,
horizon 32, DDIM 100 squared-cosine / 16, epsilon), and ``tiny`` (for tests).

Saved as JSON with a checkpoint (`to_dict` / `from_dict`); every field is validated in
``__post_init__`` with an error naming the field.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

from mof_core.action_space import ActionLayout
from mof_core.config_keys import refuse_unknown_keys
from mof_core.diffusion_config import BETA_SCHEDULES as BETA_SCHEDULES  # re-exported: the diffusion
from mof_core.diffusion_config import SchedulerConfig as SchedulerConfig  # layer owns them (old path works)
from mof_core.frames import FRAME_NAMES

# Each choice is a Literal type (for the checker) and the tuple of its values (for the validation
# in __post_init__, which is what refuses a wrong string read from a YAML / JSON / --set).
Method = Literal["mof", "dp", "moe_dp"]
Weighting = Literal["router", "uniform", "single"]
Denoiser = Literal["unet", "dit"]
LayoutName = Literal["bimanual", "bimanual_hand", "real"]
#: what the "w/ Ortho Proj" ablation projects (module docstring): nothing, state and expert
#: noise by Gram-Schmidt (the authors' code), or the state by SVD (this project's first version).
OrthoProjection = Literal["none", "gram_schmidt", "svd_state"]
#: how the per-expert auxiliary losses are combined: Σ_m (the paper) or (1/E) Σ_m (authors' code).
AuxReduction = Literal["sum", "mean"]
METHODS: tuple[Method, ...] = get_args(Method)
WEIGHTINGS: tuple[Weighting, ...] = get_args(Weighting)
DENOISERS: tuple[Denoiser, ...] = get_args(Denoiser)
LAYOUTS: tuple[LayoutName, ...] = get_args(LayoutName)
ORTHO_PROJECTIONS: tuple[OrthoProjection, ...] = get_args(OrthoProjection)
AUX_REDUCTIONS: tuple[AuxReduction, ...] = get_args(AuxReduction)
#: a boolean ``ortho_projection`` of a config written before the field became a string.
LEGACY_ORTHO_PROJECTION: dict[bool, OrthoProjection] = {False: "none", True: "svd_state"}
#: low-dimensional observation keys a policy may use (docs/interfaces.md).
LOWDIM_KEYS = ("ee_left", "ee_right", "gripper", "base_pose", "joint_pos")


def _positive_int(name: str, v: Any) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
        raise ValueError(f"{name} must be a positive integer, got {v!r}")
    return v


def _pair(name: str, v: Any) -> tuple[int, int]:
    if not (isinstance(v, list | tuple) and len(v) == 2):
        raise ValueError(f"{name} must be a pair (height, width), got {v!r}")
    return (_positive_int(f"{name}[0]", v[0]), _positive_int(f"{name}[1]", v[1]))


@dataclass
class UnetConfig:
    """Diffusion Policy's ConditionalUnet1D (App. C.3)."""

    down_dims: tuple[int, ...] = (256, 512, 1024)
    step_embed_dim: int = 128
    kernel_size: int = 5
    n_groups: int = 8
    cond_predict_scale: bool = True

    def __post_init__(self) -> None:
        self.down_dims = tuple(_positive_int("unet.down_dims[i]", d) for d in self.down_dims)
        if len(self.down_dims) < 2:
            raise ValueError(f"unet.down_dims needs at least two levels, got {self.down_dims}")
        _positive_int("unet.step_embed_dim", self.step_embed_dim)
        if self.step_embed_dim % 2 or self.step_embed_dim < 4:
            raise ValueError(f"unet.step_embed_dim must be even and ≥ 4, got {self.step_embed_dim}")
        if _positive_int("unet.kernel_size", self.kernel_size) % 2 == 0:
            raise ValueError(f"unet.kernel_size must be odd, got {self.kernel_size}")
        _positive_int("unet.n_groups", self.n_groups)
        bad = [d for d in self.down_dims if d % self.n_groups]
        if bad:
            raise ValueError(f"unet.down_dims {bad} are not divisible by unet.n_groups={self.n_groups}")


@dataclass
class DiTConfig:
    """DiT denoiser (real-robot config)."""

    d_model: int = 256
    n_layers: int = 8
    n_heads: int = 4
    mlp_ratio: float = 4.0
    step_embed_dim: int = 128

    def __post_init__(self) -> None:
        for n in ("d_model", "n_layers", "n_heads", "step_embed_dim"):
            _positive_int(f"dit.{n}", getattr(self, n))
        if self.d_model % self.n_heads:
            raise ValueError(f"dit.d_model={self.d_model} must be divisible by dit.n_heads={self.n_heads}")
        if not self.mlp_ratio > 0:
            raise ValueError(f"dit.mlp_ratio must be > 0, got {self.mlp_ratio}")


@dataclass
class CameraConfig:
    """One camera stream ``images/<name>``: crop (random in training, centre at inference),
    then an optional resize, then its own ResNet-18."""

    name: str
    #: crop window in pixels of the stored image (None: no crop)
    crop: tuple[int, int] | None = (76, 76)
    resize: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name or "/" in self.name:
            raise ValueError(f"camera name must be a non-empty string without '/', got {self.name!r}")
        self.crop = None if self.crop is None else _pair(f"camera {self.name}: crop", self.crop)
        self.resize = None if self.resize is None else _pair(f"camera {self.name}: resize", self.resize)


@dataclass
class VisionConfig:
    cameras: tuple[CameraConfig, ...] = ()
    feature_dim: int = 64
    num_keypoints: int = 32
    #: a local torchvision resnet18 ImageNet state dict (.pth or .safetensors); never downloaded.
    pretrained_path: str | None = None

    def __post_init__(self) -> None:
        self.cameras = tuple(c if isinstance(c, CameraConfig) else CameraConfig(**c) for c in self.cameras)
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"vision.cameras names must be unique, got {names}")
        _positive_int("vision.feature_dim", self.feature_dim)
        _positive_int("vision.num_keypoints", self.num_keypoints)


@dataclass
class PointCloudConfig:
    """Point-cloud branch: ``points/<camera>`` (B, T_obs, P, 3) in the base frame."""

    enabled: bool = False
    camera: str = "head"
    n_points: int = 512
    feature_dim: int = 128
    hidden: tuple[int, ...] = (64, 128, 256)

    def __post_init__(self) -> None:
        _positive_int("pointcloud.n_points", self.n_points)
        _positive_int("pointcloud.feature_dim", self.feature_dim)
        self.hidden = tuple(_positive_int("pointcloud.hidden[i]", h) for h in self.hidden)


@dataclass
class PolicyConfig:
    """A MoF policy or one of its baselines; see the module docstring."""

    name: str = "mof"
    method: Method = "mof"
    experts: tuple[str, ...] = ("base_rel", "left", "right", "rel_traj")
    canonical: str = "base_rel"
    weighting: Weighting = "router"
    lambda_aux: float = 1.0
    #: "sum" (the paper's L_aux) or "mean" (the authors' code); see the module docstring.
    aux_reduction: AuxReduction = "sum"
    #: "none", "gram_schmidt" (the authors' ablation) or "svd_state"; see the module docstring.
    ortho_projection: OrthoProjection = "none"
    layout: LayoutName = "bimanual"
    horizon: int = 16
    n_obs_steps: int = 2
    n_action_steps: int = 8
    lowdim_keys: tuple[str, ...] = ("ee_left", "ee_right", "gripper", "base_pose")
    #: width of the ``gripper`` observation (0: 2 for one-DoF grippers, 24 for the 6-DoF hands
    #: with 12 joints each) and of ``joint_pos`` (torso, arms, head of the RB-Y1).
    gripper_obs_dim: int = 0
    joint_pos_dim: int = 22
    #: frame for every expert's proprioception instead of `mof_core.frames.PROPRIO_FRAME`, per
    #: expert name (real robot: {"rel_traj": "left"}).
    proprio_frame_override: dict[str, str] = field(default_factory=dict)
    #: task objects the policy observes (``objects/<name>``: 4x4 pose in the base frame of each
    #: step, `mof_core.data.store`); each expert sees them at the newest step in its own frame
    #: (`mof_core.frames.express_objects`). Empty: a policy blind to the objects.
    objects: tuple[str, ...] = ()
    denoiser: Denoiser = "unet"
    unet: UnetConfig = field(default_factory=UnetConfig)
    dit: DiTConfig = field(default_factory=DiTConfig)
    vision: VisionConfig = field(default_factory=VisionConfig)
    pointcloud: PointCloudConfig = field(default_factory=PointCloudConfig)
    scheduler: SchedulerConfig = field(default_factory=SchedulerConfig)
    router_hidden: int = 512
    router_layers: int = 2
    #: MoE-DP: number of conditioning experts and their hidden width.
    moe_experts: int = 4
    moe_hidden: int = 512
    #: at inference, run all experts of a step as one stacked computation (False: the per-expert
    #: loop; training uses the loop unless compute_loss is told otherwise).
    batched_experts: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.unet, dict):
            self.unet = UnetConfig(**self.unet)
        if isinstance(self.dit, dict):
            self.dit = DiTConfig(**self.dit)
        if isinstance(self.vision, dict):
            self.vision = VisionConfig(**self.vision)
        if isinstance(self.pointcloud, dict):
            self.pointcloud = PointCloudConfig(**self.pointcloud)
        if isinstance(self.scheduler, dict):
            self.scheduler = SchedulerConfig(**self.scheduler)
        self.experts = tuple(self.experts)
        self.lowdim_keys = tuple(self.lowdim_keys)
        self.objects = tuple(self.objects)
        self.proprio_frame_override = dict(self.proprio_frame_override)
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.weighting not in WEIGHTINGS:
            raise ValueError(f"weighting must be one of {WEIGHTINGS}, got {self.weighting!r}")
        if not self.experts:
            raise ValueError("experts must name at least one frame")
        for e in (*self.experts, self.canonical):
            if e not in FRAME_NAMES:
                raise ValueError(f"unknown frame {e!r} in experts/canonical; known frames: {', '.join(FRAME_NAMES)}")
        if self.method in ("dp", "moe_dp"):
            if len(self.experts) != 1:
                raise ValueError(f"method {self.method!r} denoises in one frame: experts must have one entry, got {self.experts}")
            if self.canonical != self.experts[0]:
                raise ValueError(f"method {self.method!r}: canonical ({self.canonical}) must be its frame {self.experts[0]}")
        if self.method == "dp" and self.weighting != "single":
            raise ValueError("method 'dp' has weighting 'single'")
        if self.method == "moe_dp" and self.weighting != "router":
            raise ValueError("method 'moe_dp' gates its conditioning experts with a router: weighting 'router'")
        if self.method == "mof" and self.weighting == "single":
            raise ValueError("method 'mof' fuses experts with weighting 'router' or 'uniform' (use method 'dp' for one frame)")
        if not (isinstance(self.lambda_aux, int | float) and self.lambda_aux >= 0):
            raise ValueError(f"lambda_aux must be a number ≥ 0, got {self.lambda_aux!r}")
        self.lambda_aux = float(self.lambda_aux)
        if self.aux_reduction not in AUX_REDUCTIONS:
            raise ValueError(f"aux_reduction must be one of {AUX_REDUCTIONS}, got {self.aux_reduction!r}")
        if isinstance(self.ortho_projection, bool):
            self.ortho_projection = LEGACY_ORTHO_PROJECTION[self.ortho_projection]
        if self.ortho_projection not in ORTHO_PROJECTIONS:
            raise ValueError(f"ortho_projection must be one of {ORTHO_PROJECTIONS} (or a boolean of an older config: "
                             f"False → none, True → svd_state), got {self.ortho_projection!r}")
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {self.layout!r}")
        _positive_int("horizon", self.horizon)
        _positive_int("n_obs_steps", self.n_obs_steps)
        _positive_int("n_action_steps", self.n_action_steps)
        if self.n_action_steps > self.horizon:
            raise ValueError(f"n_action_steps ({self.n_action_steps}) exceeds horizon ({self.horizon})")
        for k in self.lowdim_keys:
            if k not in LOWDIM_KEYS:
                raise ValueError(f"unknown low-dimensional key {k!r}; known: {LOWDIM_KEYS}")
        for k in ("ee_left", "ee_right"):
            if k not in self.lowdim_keys:
                raise ValueError(f"lowdim_keys must include {k!r}: the frames are built from the EE poses")
        if len(set(self.objects)) != len(self.objects):
            raise ValueError(f"objects must be distinct, got {list(self.objects)}")
        for name in self.objects:
            if not isinstance(name, str) or not name or "/" in name:
                raise ValueError(f"objects: {name!r} must be a non-empty name without '/'")
        for name, frame in self.proprio_frame_override.items():
            if name not in FRAME_NAMES or frame not in ("base", "left", "right"):
                raise ValueError(f"proprio_frame_override {name!r}: {frame!r} must map a frame to base/left/right")
        if self.denoiser not in DENOISERS:
            raise ValueError(f"denoiser must be one of {DENOISERS}, got {self.denoiser!r}")
        if self.denoiser == "unet" and self.horizon % (2 ** (len(self.unet.down_dims) - 1)):
            raise ValueError(f"horizon {self.horizon} must be a multiple of {2 ** (len(self.unet.down_dims) - 1)} for the U-Net")
        if not isinstance(self.gripper_obs_dim, int) or self.gripper_obs_dim < 0:
            raise ValueError(f"gripper_obs_dim must be an integer ≥ 0 (0: derived from the layout), got {self.gripper_obs_dim!r}")
        _positive_int("joint_pos_dim", self.joint_pos_dim)
        _positive_int("router_hidden", self.router_hidden)
        _positive_int("router_layers", self.router_layers)
        _positive_int("moe_experts", self.moe_experts)
        _positive_int("moe_hidden", self.moe_hidden)

    # ------------------------------------------------------------------ derived
    @property
    def action_layout(self) -> ActionLayout:
        if self.layout == "bimanual":
            return ActionLayout.bimanual(1)
        if self.layout == "bimanual_hand":
            return ActionLayout.bimanual(6)
        return ActionLayout.real()

    @property
    def gripper_obs_width(self) -> int:
        if self.gripper_obs_dim:
            return self.gripper_obs_dim
        return 24 if self.layout == "bimanual_hand" else 2

    @property
    def has_router(self) -> bool:
        """MoF-MoE: a router weighs the frame experts (what the router analysis reads)."""
        return self.method == "mof" and self.weighting == "router"

    @property
    def obs_keys(self) -> tuple[str, ...]:
        """Every observation key the policy reads: its low-dim features, ``base_pose`` whenever the
        history has more than one step (odometry brings older steps into the newest base frame,
        `mof_core.frames.express_proprio`), ``objects/<name>``, images, points."""
        keys = list(self.lowdim_keys)
        if self.n_obs_steps > 1 and "base_pose" not in keys:
            keys.append("base_pose")
        keys += [f"objects/{o}" for o in self.objects] + [f"images/{c.name}" for c in self.vision.cameras]
        if self.pointcloud.enabled:
            keys.append(f"points/{self.pointcloud.camera}")
        return tuple(keys)

    @property
    def frames_needed(self) -> tuple[str, ...]:
        """Frames the normalizer must be fitted in: the experts' and the canonical one."""
        return tuple(dict.fromkeys((self.canonical, *self.experts)))

    # ------------------------------------------------------------------ JSON
    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        return json.loads(json.dumps(d))  # tuples → lists: what JSON gives back

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PolicyConfig:
        refuse_unknown_keys(d, cls)
        d = dict(d)
        sub = {"unet": UnetConfig, "dit": DiTConfig, "pointcloud": PointCloudConfig, "scheduler": SchedulerConfig}
        for key, kind in sub.items():
            if key in d and isinstance(d[key], dict):
                refuse_unknown_keys(d[key], kind, key)
                d[key] = kind(**d[key])
        if "vision" in d and isinstance(d["vision"], dict):
            v = dict(d["vision"])
            refuse_unknown_keys(v, VisionConfig, "vision")
            v["cameras"] = tuple(
                CameraConfig(name=c["name"], crop=None if c.get("crop", (76, 76)) is None else tuple(c.get("crop", (76, 76))),
                             resize=None if c.get("resize") is None else tuple(c["resize"]))
                if isinstance(c, dict) else c
                for c in v.get("cameras", ())
            )
            d["vision"] = VisionConfig(**v)
        return cls(**d)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1)

    @classmethod
    def from_json(cls, s: str) -> PolicyConfig:
        return cls.from_dict(json.loads(s))

    def replace(self, **changes: Any) -> PolicyConfig:
        """A validated copy with `changes` (nested configs as dataclasses or dicts)."""
        d = self.to_dict()
        for k, v in changes.items():
            d[k] = dataclasses.asdict(v) if dataclasses.is_dataclass(v) and not isinstance(v, type) else v
        return PolicyConfig.from_dict(json.loads(json.dumps(d)))


# ----------------------------------------------------------------------------------------------
# Presets
# ----------------------------------------------------------------------------------------------
def _sim_cameras() -> tuple[CameraConfig, ...]:
    return tuple(CameraConfig(n, crop=(76, 76)) for n in ("head", "left_wrist", "right_wrist"))


def _tiny() -> PolicyConfig:
    return PolicyConfig(
        name="tiny", unet=UnetConfig(down_dims=(16, 32, 64), step_embed_dim=16, kernel_size=3, n_groups=8),
        router_hidden=32, moe_hidden=32, scheduler=SchedulerConfig(num_train_timesteps=20, num_inference_steps=4),
        horizon=8, n_action_steps=4,
    )


def _small() -> PolicyConfig:
    return PolicyConfig(
        name="small", unet=UnetConfig(down_dims=(32, 64, 128), step_embed_dim=32, kernel_size=5, n_groups=8),
        router_hidden=128, moe_hidden=128,
    )


def _paper() -> PolicyConfig:
    return PolicyConfig(name="paper", vision=VisionConfig(cameras=_sim_cameras()))


def _real() -> PolicyConfig:
    return PolicyConfig(
        name="real",
        experts=("left", "right", "rel_traj"),
        canonical="left",
        layout="real",
        horizon=32,
        n_action_steps=16,
        lowdim_keys=("ee_left", "ee_right", "gripper"),
        proprio_frame_override={"rel_traj": "left"},
        denoiser="dit",
        # App. D.2: head resized to 224×224; wrists cropped and resized to 96×96 (set the crop for
        # the recorded wrist resolution; None keeps the full frame)
        vision=VisionConfig(cameras=(CameraConfig("head", crop=None, resize=(224, 224)),
                                     CameraConfig("left_wrist", crop=None, resize=(96, 96)),
                                     CameraConfig("right_wrist", crop=None, resize=(96, 96)))),
        pointcloud=PointCloudConfig(enabled=True, camera="head", n_points=512),
        scheduler=SchedulerConfig(num_train_timesteps=100, num_inference_steps=16, beta_schedule="squaredcos_cap_v2"),
    )


PRESETS = {"tiny": _tiny, "small": _small, "paper": _paper, "real": _real}

#: named variants: the baselines and ablations of the paper, applied to any preset.
VARIANTS = (
    "mof_moe", "mof_ensemble", "dp_base", "dp_base_rel", "dp_left", "dp_right", "dp_rel_traj",
    "moe_dp", "same_frame_ensemble", "no_aux", "aux_mean", "ortho_proj",
    "canonical_left", "canonical_right", "canonical_rel_traj",
    "without_base_rel", "without_left", "without_right", "without_rel_traj",
)


def with_variant(config: PolicyConfig, variant: str) -> PolicyConfig:
    """The config of a named baseline / ablation of `config` (see VARIANTS).

    dp_<frame>: single-frame DP in that frame. moe_dp: MoE in the conditioning pathway, one action
    frame (the canonical one). same_frame_ensemble: as many denoisers as `config` has experts, all
    in the canonical frame, uniform weights. canonical_<frame>, without_<frame>, no_aux,
    ortho_proj: the ablations of Table 3 (App. E); ortho_proj is the authors' version
    (``ortho_projection="gram_schmidt"``, module docstring). aux_mean: the auxiliary loss as the
    authors' code reduces it, (1/E) Σ_m instead of the paper's Σ_m (``aux_reduction="mean"``).
    """
    name = f"{config.name}+{variant}"
    if variant == "mof_moe":
        return config.replace(name=name, method="mof", weighting="router")
    if variant == "mof_ensemble":
        return config.replace(name=name, method="mof", weighting="uniform")
    if variant.startswith("dp_"):
        frame = variant[3:]
        return config.replace(name=name, method="dp", experts=(frame,), canonical=frame, weighting="single", lambda_aux=0.0)
    if variant == "moe_dp":
        c = config.canonical
        return config.replace(name=name, method="moe_dp", experts=(c,), canonical=c, weighting="router", lambda_aux=0.0)
    if variant == "same_frame_ensemble":
        c = config.canonical
        return config.replace(name=name, method="mof", experts=(c,) * len(config.experts), weighting="uniform")
    if variant == "no_aux":
        return config.replace(name=name, lambda_aux=0.0)
    if variant == "aux_mean":
        return config.replace(name=name, aux_reduction="mean")
    if variant == "ortho_proj":
        return config.replace(name=name, ortho_projection="gram_schmidt")
    if variant.startswith("canonical_"):
        return config.replace(name=name, canonical=variant[len("canonical_"):])
    if variant.startswith("without_"):
        frame = variant[len("without_"):]
        if frame not in config.experts:
            raise ValueError(f"variant {variant!r}: {frame} is not an expert of {config.name} ({config.experts})")
        rest = tuple(e for e in config.experts if e != frame)
        if not rest:
            raise ValueError(f"variant {variant!r} would leave no expert")
        return config.replace(name=name, experts=rest)
    raise ValueError(f"unknown variant {variant!r}; known: {', '.join(VARIANTS)}")


def preset(name: str, variant: str | None = None, **changes: Any) -> PolicyConfig:
    """A named preset (tiny, small, paper, real), optionally a variant of it and field changes.

    ``preset("paper", "dp_base")`` is the paper-size DP in the base frame."""
    if name not in PRESETS:
        raise ValueError(f"unknown policy preset {name!r}; known: {sorted(PRESETS)}")
    config = PRESETS[name]()
    if variant is not None:
        config = with_variant(config, variant)
    return config.replace(**changes) if changes else config
