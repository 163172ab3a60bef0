"""Typed training configuration, named presets, and ``--set key=value`` overrides.

A *run* is a policy config plus a ``TrainConfig``; on disk (a config file, or a checkpoint's
config.json) it is the JSON object ``{"policy": {...}, "train": {...}}``. The policy part is
the policy engineer's ``PolicyConfig.to_dict()``; this module only owns ``TrainConfig``.

Defaults follow the paper's Appendix (AdamW lr 1e-4, weight decay 1e-6, betas (0.95, 0.999),
cosine schedule with 500 warmup steps, EMA); the presets in ``NAMED_CONFIGS`` shrink the model
and the warmup for this 2-core CPU machine.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mof_core.config_keys import refuse_unknown_keys

#: = mof_core.normalizer.POSITION_SCALE_MODES (spelled out: importing the normalizer pulls in
#: torch, and the config is read by commands that never need it; a test keeps the two equal)
POSITION_SCALE_MODES = ("per_frame", "shared", "canonical")


@dataclass
class TrainConfig:
    """Optimizer, schedule, EMA and bookkeeping of one training run.

    ``steps`` counts optimizer steps; one optimizer step consumes ``grad_accum_steps`` batches
    of ``batch_size`` samples on each process (the effective batch is
    ``batch_size · grad_accum_steps · world_size``).
    """

    steps: int = 2000
    batch_size: int = 64
    grad_accum_steps: int = 1
    lr: float = 1e-4
    weight_decay: float = 1e-6
    betas: tuple[float, float] = (0.95, 0.999)
    warmup_steps: int = 500
    #: clip the global gradient norm to this value (0: off).
    grad_clip_norm: float = 0.0
    use_ema: bool = True
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    seed: int = 0
    #: save a checkpoint every this many steps (0: only at the end).
    checkpoint_every: int = 0
    log_every: int = 50
    #: episodes held out (the last ones of the store) for the validation loss; 0: none.
    val_episodes: int = 0
    device: str = "cpu"
    #: torch intra-op threads per process (the CI machine has 2 cores for everybody).
    num_threads: int = 2
    #: the normalizer's position scale (mof_core.normalizer): "canonical" (every frame gets the
    #: canonical frame's scale: the normalized noise map is orthogonal, every expert sees
    #: unit-variance noise, and the diffusion noise in metres is that of a single-frame DP in the
    #: canonical frame), "shared" (the largest frame's scale everywhere) or "per_frame" (one per
    #: frame; the noise map carries s_c/s_m, large for a frame in which the targets barely move).
    #: Measured on the Fig. 1 data (docs/training.md): per_frame trained MoF worst; with the base_rel
    #: canonical, canonical = shared.
    normalizer_position_scale: str = "canonical"
    #: fix s_m of every frame to this many metres instead of the fitted one (None: fitted); for
    #: comparisons at one physical noise level (the Fig. 1 experiment's ``@scale_of_<frame>``).
    normalizer_position_scale_m: float | None = None

    def __post_init__(self) -> None:
        self.betas = (float(self.betas[0]), float(self.betas[1]))
        positive = {"steps": self.steps, "batch_size": self.batch_size, "grad_accum_steps": self.grad_accum_steps,
                    "log_every": self.log_every, "num_threads": self.num_threads}
        for name, value in positive.items():
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"TrainConfig.{name} must be a positive integer, got {value!r}")
        non_negative = {"warmup_steps": self.warmup_steps, "checkpoint_every": self.checkpoint_every,
                        "val_episodes": self.val_episodes, "seed": self.seed}
        for name, value in non_negative.items():
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ValueError(f"TrainConfig.{name} must be an integer >= 0, got {value!r}")
        if not self.lr > 0:
            raise ValueError(f"TrainConfig.lr must be > 0, got {self.lr}")
        if self.weight_decay < 0:
            raise ValueError(f"TrainConfig.weight_decay must be >= 0, got {self.weight_decay}")
        if not all(0.0 <= b < 1.0 for b in self.betas):
            raise ValueError(f"TrainConfig.betas must lie in [0, 1), got {self.betas}")
        if self.grad_clip_norm < 0:
            raise ValueError(f"TrainConfig.grad_clip_norm must be >= 0 (0: off), got {self.grad_clip_norm}")
        if not 0.0 <= self.ema_max_decay < 1.0:
            raise ValueError(f"TrainConfig.ema_max_decay must lie in [0, 1), got {self.ema_max_decay}")
        if self.ema_power <= 0:
            raise ValueError(f"TrainConfig.ema_power must be > 0, got {self.ema_power}")
        if self.normalizer_position_scale not in POSITION_SCALE_MODES:
            raise ValueError(f"TrainConfig.normalizer_position_scale must be one of {POSITION_SCALE_MODES}, "
                             f"got {self.normalizer_position_scale!r}")
        if self.normalizer_position_scale_m is not None:
            v = self.normalizer_position_scale_m
            if not (isinstance(v, int | float) and not isinstance(v, bool) and v > 0
                    and float(self.normalizer_position_scale_m) < float("inf")):
                raise ValueError("TrainConfig.normalizer_position_scale_m must be None or a finite number > 0, "
                                 f"got {self.normalizer_position_scale_m!r}")
            self.normalizer_position_scale_m = float(self.normalizer_position_scale_m)
        if not isinstance(self.device, str) or not self.device:
            raise ValueError(f"TrainConfig.device must be a device string, got {self.device!r}")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["betas"] = list(self.betas)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        refuse_unknown_keys(d, cls)
        d = dict(d)
        if "betas" in d:
            d["betas"] = tuple(d["betas"])
        return cls(**d)


@dataclass
class RunConfig:
    """What ``mof train`` runs: a policy config (as a dict, built by ``build_policy``) and a TrainConfig."""

    policy: dict[str, Any] = field(default_factory=dict)
    train: TrainConfig = field(default_factory=TrainConfig)
    #: the preset or file this run came from (informational).
    name: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.policy, dict):
            raise ValueError(f"RunConfig.policy must be a dict, got {type(self.policy).__name__}")
        if isinstance(self.train, dict):
            self.train = TrainConfig.from_dict(self.train)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "policy": dict(self.policy), "train": self.train.to_dict()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RunConfig:
        unknown = set(d) - {"name", "policy", "train"}
        if unknown:
            raise ValueError(f"unknown run config keys {sorted(unknown)}; a run config has 'policy', 'train' (and 'name')")
        return cls(policy=dict(d.get("policy", {})), train=TrainConfig.from_dict(dict(d.get("train", {}))),
                   name=str(d.get("name", "")))


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"train.lr=3e-4"`` → (["train", "lr"], 3e-4). The value is JSON if it parses, else a string."""
    if "=" not in text:
        raise ValueError(f"override {text!r} must look like section.key=value (e.g. train.lr=3e-4)")
    key, raw = text.split("=", 1)
    path = [p for p in key.strip().split(".")]
    if len(path) < 2 or any(not p for p in path) or path[0] not in ("policy", "train"):
        raise ValueError(f"override key {key!r} must start with 'policy.' or 'train.' (e.g. policy.horizon=32)")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return path, value


def apply_overrides(config: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """A copy of a run-config dict with ``section.key[.sub]=value`` overrides applied.

    A key that does not exist yet in ``train`` is refused (typos must not pass silently);
    policy keys are checked by the policy config when it is built.
    """
    out = json.loads(json.dumps(config))
    known_train = {f.name for f in dataclasses.fields(TrainConfig)}
    for text in overrides:
        path, value = parse_override(text)
        if path[0] == "train" and path[1] not in known_train:
            raise ValueError(f"override {text!r}: TrainConfig has no field {path[1]!r}; fields are {sorted(known_train)}")
        node = out.setdefault(path[0], {})
        for p in path[1:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ValueError(f"override {text!r}: {p!r} is not a nested section")
        node[path[-1]] = value
    return out


def load_run_config(name_or_path: str, overrides: list[str] | None = None) -> RunConfig:
    """A preset (``NAME[:VARIANT]``, see `named_config`) or a path to a JSON run config, with overrides."""
    path = Path(name_or_path)
    if path.suffix == ".json" or path.exists():
        if not path.is_file():
            raise FileNotFoundError(f"run config file {path} does not exist")
        try:
            base = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"run config file {path} is not valid JSON: {exc}") from exc
        if not isinstance(base, dict):
            raise ValueError(f"run config file {path} must hold a JSON object")
        base.setdefault("name", path.stem)
    else:
        base = named_config(name_or_path)  # ValueError naming the presets when unknown
    return RunConfig.from_dict(apply_overrides(base, list(overrides or [])))


# ---------------------------------------------------------------------------------------------
# Presets: ``NAME`` or ``NAME:VARIANT`` where NAME is a policy preset of
# `mof_core.policy.config.PRESETS` and VARIANT one of its `VARIANTS` (e.g. ``small:dp_left``).
# The train part sizes the run for the hardware the preset is meant for.

#: TrainConfig changes per policy preset.
PRESET_TRAIN: dict[str, dict[str, Any]] = {
    # tests: a few steps, one thread
    "tiny": {"steps": 50, "batch_size": 16, "warmup_steps": 5, "lr": 1e-3, "log_every": 10, "num_threads": 1},
    # low-dimensional sim on 2 CPU cores: minutes, not hours (lr raised from the paper's 1e-4
    # because the run is ~100x shorter than the paper's 500 epochs)
    "small": {"steps": 3000, "batch_size": 64, "warmup_steps": 100, "lr": 3e-4, "log_every": 50},
    # the paper's App. C.3 schedule (GPU)
    "paper": {"steps": 200_000, "batch_size": 128, "warmup_steps": 500, "lr": 1e-4, "checkpoint_every": 10_000},
    # App. D.2: lr 7.5e-5, batch 16, gradient accumulation 2, 50 warmup steps
    "real": {"steps": 100_000, "batch_size": 16, "grad_accum_steps": 2, "warmup_steps": 50, "lr": 7.5e-5,
             "checkpoint_every": 10_000},
}


#: run presets of this module on top of a policy preset: name -> (policy preset, policy changes).
#: ``lowdim``: the low-dimensional sim setting that learns in minutes on 2 CPU cores: the small
#: preset's U-Net is replaced by two wider levels (Diffusion Policy's U-Net drops the
#: full-resolution skip, so its top level must be wide enough to carry a 20-D chunk), and the
#: odometry base pose is left out of the observations.
RUN_PRESETS: dict[str, tuple[str, dict[str, Any]]] = {
    "lowdim": ("small", {"unet": {"down_dims": [64, 128], "step_embed_dim": 32, "kernel_size": 3, "n_groups": 8,
                                  "cond_predict_scale": True},
                         "lowdim_keys": ["ee_left", "ee_right", "gripper"]}),
}
PRESET_TRAIN["lowdim"] = {"steps": 2000, "batch_size": 32, "warmup_steps": 50, "lr": 1e-3, "log_every": 50,
                          "checkpoint_every": 500}


def named_config(name: str) -> dict[str, Any]:
    """The run-config dict of ``NAME``, ``NAME:VARIANT`` or ``NAME:VARIANT+VARIANT…`` (variants
    applied left to right, e.g. ``small:mof_ensemble+ortho_proj``). NAME is a policy preset or
    a run preset of `RUN_PRESETS`."""
    from mof_core.policy.config import PRESETS, VARIANTS, preset, with_variant

    base, _, variants = name.partition(":")
    if base not in PRESETS and base not in RUN_PRESETS:
        raise ValueError(f"unknown config {name!r}: presets are {sorted([*PRESETS, *RUN_PRESETS])} (optionally "
                         f":VARIANT[+VARIANT], variants {', '.join(VARIANTS)})")
    if base in RUN_PRESETS:
        policy_preset, changes = RUN_PRESETS[base]
        policy = preset(policy_preset).replace(name=base, **changes)
    else:
        policy = preset(base)
    for variant in filter(None, variants.split("+")):
        policy = with_variant(policy, variant)
    return {"name": name, "policy": policy.to_dict(), "train": dict(PRESET_TRAIN.get(base, {}))}


def is_named_config(name: str) -> bool:
    from mof_core.policy.config import PRESETS

    return name.partition(":")[0] in PRESETS or name.partition(":")[0] in RUN_PRESETS
