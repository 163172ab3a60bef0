"""Checkpoints: a directory of safetensors weights and one JSON config. No pickle anywhere.

Layout of ``<dir>/`` (format ``mof-checkpoint``, schema version 2)::

    config.json            schema_version, format, step, run config (policy config + TrainConfig),
                           action layout, normalizer statistics, train state (optimizer param
                           groups, schedule step, EMA step, data position), sha256 of each file
                           (``files``, the manifest) and ``config_sha256``: the sha256 of the
                           config itself (`config_sha256`: its canonical JSON without that key)
    model.safetensors      ``ema/<name>``: the EMA weights (what inference uses) and
                           ``raw/<name>``: the optimizer's weights (what training resumes from)
    optimizer.safetensors  AdamW moments ``state/<param index>/<key>`` and the RNG states
                           ``rng/torch`` (the global generator compute_loss draws noise from)

`save_checkpoint` writes into ``<dir>.tmp`` and renames it, so a crash never leaves a half
checkpoint under the final name. `load_checkpoint` refuses, with an error naming the problem, a
missing directory or file (FileNotFoundError), a config.json that is not valid JSON or not a
checkpoint of this format or version, a config whose content differs from its recorded
``config_sha256`` (an edited config: a horizon changed from 16 to 32 would build another policy
around the same weights), a file whose sha256 differs from the one recorded (a corrupt or swapped
file), and weights whose names or shapes do not match the policy the config
builds (ValueError). Nothing is loaded into a policy before all checks pass.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from mof_core.action_space import ActionLayout
from mof_core.normalizer import FrameNormalizer
from mof_core.train.config import RunConfig

if TYPE_CHECKING:
    from mof_core.policy.config import PolicyConfig
    from mof_core.policy.mof import MoFPolicy

FORMAT = "mof-checkpoint"
SCHEMA_VERSION = 2
#: what each schema version added (for the refusal message of an older checkpoint).
SCHEMA_CHANGES: dict[int, str] = {2: "config.json covered by its own sha256 (config_sha256)"}
CONFIG_FILE = "config.json"
MODEL_FILE = "model.safetensors"
OPTIMIZER_FILE = "optimizer.safetensors"
#: name of the symlink in a run directory that points at its newest checkpoint
LATEST = "latest"


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def config_sha256(config: dict[str, Any]) -> str:
    """sha256 of a checkpoint config's content: canonical JSON (sorted keys, no spaces) of every key
    but ``config_sha256``. Reformatting config.json keeps it; changing any value does not."""
    body = {k: v for k, v in config.items() if k != "config_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


@dataclass
class TrainState:
    """Everything besides weights that an exact resume needs."""

    step: int = 0
    schedule_step: int = 0
    ema_step: int = 0
    #: data position: epoch of the permutation and samples consumed in it (per rank)
    epoch: int = 0
    epoch_position: int = 0
    optimizer_param_groups: list[dict[str, Any]] = field(default_factory=list)
    optimizer_state: dict[str, torch.Tensor] = field(default_factory=dict)
    torch_rng_state: torch.Tensor | None = None

    def json_part(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "schedule_step": self.schedule_step,
            "ema_step": self.ema_step,
            "epoch": self.epoch,
            "epoch_position": self.epoch_position,
            "optimizer_param_groups": self.optimizer_param_groups,
        }


def optimizer_to_tensors(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], list[dict[str, Any]]]:
    """An optimizer's state_dict as flat tensors ``state/<i>/<key>`` plus JSON-able param groups."""
    sd = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    for idx, state in sd["state"].items():
        for key, value in state.items():
            t = value if torch.is_tensor(value) else torch.tensor(value)
            tensors[f"state/{idx}/{key}"] = t.detach().cpu().contiguous()
    groups = [{k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items()} for g in sd["param_groups"]]
    return tensors, groups


#: param-group keys that choose an implementation of the same update, kept from the live optimizer
_UPDATE_IMPLEMENTATION = ("foreach", "fused", "capturable", "differentiable")


def optimizer_from_tensors(optimizer: torch.optim.Optimizer, tensors: dict[str, torch.Tensor],
                           groups: list[dict[str, Any]]) -> None:
    """Inverse of `optimizer_to_tensors` (checks the parameter count of every group)."""
    current = optimizer.state_dict()
    if len(groups) != len(current["param_groups"]):
        raise ValueError(f"optimizer state has {len(groups)} param groups, the optimizer has {len(current['param_groups'])}")
    for saved, now in zip(groups, current["param_groups"]):
        if len(saved["params"]) != len(now["params"]):
            raise ValueError(f"optimizer param group has {len(saved['params'])} params saved, {len(now['params'])} now")
    state: dict[int, dict[str, torch.Tensor]] = {}
    for name, value in tensors.items():
        _, idx, key = name.split("/", 2)
        state.setdefault(int(idx), {})[key] = value
    # how the update runs (fused / foreach kernels) is the optimizer's own choice, not state: a
    # checkpoint written by a foreach optimizer resumes in a fused one and vice versa
    fixed_groups = [{**{k: (tuple(v) if k == "betas" else v) for k, v in g.items()},
                     **{k: now[k] for k in _UPDATE_IMPLEMENTATION if k in now}}
                    for g, now in zip(groups, current["param_groups"])]
    optimizer.load_state_dict({"state": state, "param_groups": fixed_groups})


def save_checkpoint(
    directory: str | Path,
    policy: nn.Module,
    run_config: RunConfig,
    normalizer: FrameNormalizer,
    ema_weights: dict[str, torch.Tensor] | None,
    train_state: TrainState,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write a checkpoint directory (see the module docstring); returns its path."""
    directory = Path(directory)
    tmp = directory.with_name(directory.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    raw = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    ema = raw if ema_weights is None else {k: v.detach().cpu().contiguous() for k, v in ema_weights.items()}
    if set(ema) != set(raw):
        raise ValueError("EMA weights and policy weights have different names")
    # safetensors refuses tensors sharing storage; clone so that EMA-less checkpoints work too
    tensors = {f"ema/{k}": v.clone() for k, v in ema.items()}
    tensors.update({f"raw/{k}": v.clone() for k, v in raw.items()})
    save_file(tensors, str(tmp / MODEL_FILE))
    opt = dict(train_state.optimizer_state)
    if train_state.torch_rng_state is not None:
        opt["rng/torch"] = train_state.torch_rng_state.detach().cpu().contiguous()
    save_file(opt if opt else {"rng/empty": torch.zeros(0)}, str(tmp / OPTIMIZER_FILE))
    policy_config = cast("PolicyConfig", policy.config).to_dict() if hasattr(policy, "config") else dict(run_config.policy)
    config = {
        "format": FORMAT,
        "schema_version": SCHEMA_VERSION,
        "step": train_state.step,
        "created_unix": time.time(),
        "run": {**run_config.to_dict(), "policy": policy_config},
        "layout": normalizer.layout.to_dict(),
        "normalizer": normalizer.to_dict(),
        "train_state": train_state.json_part(),
        "files": {MODEL_FILE: sha256_of(tmp / MODEL_FILE), OPTIMIZER_FILE: sha256_of(tmp / OPTIMIZER_FILE)},
        "extra": extra or {},
    }
    # hash what a reader will parse (the JSON round trip), not the in-memory values
    config = json.loads(json.dumps(config))
    config["config_sha256"] = config_sha256(config)
    (tmp / CONFIG_FILE).write_text(json.dumps(config, indent=2, sort_keys=True))
    if directory.exists():
        shutil.rmtree(directory)
    os.replace(tmp, directory)
    return directory


def point_latest(run_dir: str | Path, checkpoint_dir: str | Path) -> None:
    """Make ``<run_dir>/latest`` a symlink to ``checkpoint_dir`` (replaced atomically)."""
    run_dir = Path(run_dir)
    link = run_dir / LATEST
    tmp = run_dir / (LATEST + ".tmp")
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    os.symlink(os.path.relpath(Path(checkpoint_dir), run_dir), tmp)
    os.replace(tmp, link)


def resolve_checkpoint_dir(path: str | Path) -> Path:
    """A checkpoint directory, or a run directory whose ``latest`` points at one."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    if not path.is_dir():
        raise FileNotFoundError(f"checkpoint {path} is not a directory (a checkpoint is a directory with {CONFIG_FILE})")
    if not (path / CONFIG_FILE).exists() and (path / LATEST).exists():
        path = (path / LATEST).resolve()
    if not (path / CONFIG_FILE).is_file():
        raise FileNotFoundError(f"checkpoint {path} has no {CONFIG_FILE}")
    return path


def read_checkpoint_config(path: str | Path) -> tuple[Path, dict[str, Any]]:
    """(directory, config.json contents) after the format, version and hash checks."""
    directory = resolve_checkpoint_dir(path)
    try:
        config = json.loads((directory / CONFIG_FILE).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"checkpoint {directory}: {CONFIG_FILE} is not valid JSON ({exc})") from exc
    if not isinstance(config, dict) or config.get("format") != FORMAT:
        raise ValueError(f"checkpoint {directory}: {CONFIG_FILE} is not a {FORMAT} config")
    version = config.get("schema_version")
    if isinstance(version, int) and not isinstance(version, bool) and 0 < version < SCHEMA_VERSION:
        added = "; ".join(SCHEMA_CHANGES[v] for v in range(version + 1, SCHEMA_VERSION + 1) if v in SCHEMA_CHANGES)
        raise ValueError(f"checkpoint {directory}: schema version {version}, this code reads {SCHEMA_VERSION} "
                         f"(adds {added}): retrain it with `mof train`")
    if version != SCHEMA_VERSION:
        raise ValueError(
            f"checkpoint {directory}: unknown schema version {config.get('schema_version')!r} (this code reads {SCHEMA_VERSION})"
        )
    recorded = config.get("config_sha256")
    if not isinstance(recorded, str):
        raise ValueError(f"checkpoint {directory}: {CONFIG_FILE} records no sha256 of itself (config_sha256)")
    actual = config_sha256(config)
    if actual != recorded:
        raise ValueError(f"checkpoint {directory}: {CONFIG_FILE} was edited or is corrupt (sha256 of its content "
                         f"{actual[:12]}… != recorded {recorded[:12]}…); a checkpoint's config belongs to its weights")
    for key in ("run", "layout", "normalizer", "train_state", "files"):
        if key not in config:
            raise ValueError(f"checkpoint {directory}: {CONFIG_FILE} has no {key!r}")
    return directory, config


def _verified(directory: Path, config: dict[str, Any], name: str) -> Path:
    path = directory / name
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {directory}: {name} is missing")
    want = config["files"].get(name)
    if want is None:
        raise ValueError(f"checkpoint {directory}: {CONFIG_FILE} records no sha256 for {name}")
    got = sha256_of(path)
    if got != want:
        raise ValueError(f"checkpoint {directory}: {name} is corrupt or was replaced (sha256 {got[:12]}… != recorded {want[:12]}…)")
    return path


def _load_tensors(path: Path) -> dict[str, torch.Tensor]:
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise ValueError(f"{path} is not a readable safetensors file ({exc})") from exc


def check_weights_match(policy: nn.Module, weights: dict[str, torch.Tensor], what: str) -> None:
    """ValueError naming the missing, unexpected, or differently shaped tensors."""
    expected = {k: tuple(v.shape) for k, v in policy.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in weights.items()}
    missing = sorted(set(expected) - set(got))
    extra = sorted(set(got) - set(expected))
    shapes = sorted(k for k in set(expected) & set(got) if expected[k] != got[k])
    if missing or extra or shapes:
        parts = []
        if missing:
            parts.append(f"missing {missing[:5]}{' …' if len(missing) > 5 else ''}")
        if extra:
            parts.append(f"unexpected {extra[:5]}{' …' if len(extra) > 5 else ''}")
        if shapes:
            parts.append("shape mismatch " + ", ".join(f"{k}: file {got[k]} vs config {expected[k]}" for k in shapes[:5]))
        raise ValueError(f"{what}: weights do not match the policy its config builds ({'; '.join(parts)})")


def build_policy_from_config(policy_config: dict[str, Any]) -> MoFPolicy:
    """The policy engineer's ``build_policy`` on a config dict (``PolicyConfig.from_dict``)."""
    from mof_core.policy import build_policy
    from mof_core.policy.config import PolicyConfig

    try:
        config = PolicyConfig.from_dict(policy_config)
    except (TypeError, KeyError) as exc:
        raise ValueError(f"policy config is not valid: {exc}") from exc
    return build_policy(config)


@dataclass
class LoadedCheckpoint:
    directory: Path
    config: dict[str, Any]
    run_config: RunConfig
    policy: MoFPolicy
    normalizer: FrameNormalizer
    ema_weights: dict[str, torch.Tensor]
    raw_weights: dict[str, torch.Tensor]
    train_state: TrainState | None


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu", for_resume: bool = False) -> LoadedCheckpoint:
    """Load and verify a checkpoint (see the module docstring for what is refused).

    The returned policy carries the EMA weights and the normalizer. With ``for_resume`` the
    optimizer file is verified and read into ``train_state`` too.
    """
    directory, config = read_checkpoint_config(path)
    model_path = _verified(directory, config, MODEL_FILE)
    opt_path = _verified(directory, config, OPTIMIZER_FILE) if for_resume else None
    try:
        run_config = RunConfig.from_dict({k: v for k, v in config["run"].items()})
        layout = ActionLayout.from_dict(config["layout"])
        normalizer = FrameNormalizer.from_dict(config["normalizer"])
    except (ValueError, TypeError, KeyError) as exc:
        raise ValueError(f"checkpoint {directory}: {CONFIG_FILE} is inconsistent ({exc})") from exc
    if normalizer.layout != layout:
        raise ValueError(f"checkpoint {directory}: the normalizer's layout differs from the checkpoint's layout")
    policy = build_policy_from_config(run_config.policy)
    policy_layout = getattr(policy, "layout", None)
    if policy_layout is not None and policy_layout != layout:
        raise ValueError(f"checkpoint {directory}: its policy config builds layout {policy_layout.channel_names} "
                         f"but the checkpoint records {layout.channel_names}")
    policy.set_normalizer(normalizer)
    tensors = _load_tensors(model_path)
    ema = {k[4:]: v for k, v in tensors.items() if k.startswith("ema/")}
    raw = {k[4:]: v for k, v in tensors.items() if k.startswith("raw/")}
    check_weights_match(policy, ema, f"checkpoint {directory} ({MODEL_FILE}, EMA)")
    check_weights_match(policy, raw, f"checkpoint {directory} ({MODEL_FILE}, raw)")
    train_state = None
    if opt_path is not None:
        opt = _load_tensors(opt_path)
        js = config["train_state"]
        train_state = TrainState(
            step=int(js["step"]), schedule_step=int(js["schedule_step"]), ema_step=int(js["ema_step"]),
            epoch=int(js["epoch"]), epoch_position=int(js["epoch_position"]),
            optimizer_param_groups=list(js["optimizer_param_groups"]),
            optimizer_state={k: v for k, v in opt.items() if k.startswith("state/")},
            torch_rng_state=opt.get("rng/torch"),
        )
    policy.load_state_dict(ema)
    policy.to(device)
    return LoadedCheckpoint(directory, config, run_config, policy, normalizer, ema, raw, train_state)


def load_policy(path: str | Path, device: str | torch.device = "cpu") -> MoFPolicy:
    """The trained policy of a checkpoint (or run) directory, EMA weights, eval mode, on ``device``."""
    policy = load_checkpoint(path, device=device).policy
    policy.eval()
    return policy
