"""Loading a trained policy for inference: one copy of the weights, in the inference dtype.

`load_policy_for_inference(path, device, dtype)` reads a checkpoint directory
(`mof_core.train.checkpoint`, same checks: format, version, sha256, names and shapes) and builds
the policy so that its weights exist once in memory:

* the frame experts are built on the ``meta`` device (no storage), then allocated once as the
  stacked tensors of the batched executor, directly in ``dtype`` (`MoFPolicy.set_inference_dtype`);
* only the EMA weights (what inference uses) are read, tensor by tensor, with plain reads from
  the file (no memory map: mapped pages would count as resident memory) into the parameters'
  storage (converted on the way for bf16), so the transient is one tensor.

`load_checkpoint` (training, resume) reads everything, both weight sets, as before; the two agree
on the weights (tests). `weights_bytes` and `peak_rss_bytes` are what `mof bench policy` reports.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

if TYPE_CHECKING:  # the policy modules are imported once the checkpoint passed its checks
    from mof_core.policy.mof import MoFPolicy

#: the inference dtypes by their command-line names
DTYPES: dict[str, torch.dtype] = {"fp32": torch.float32, "bf16": torch.bfloat16}
_SAFETENSORS_DTYPES: dict[str, tuple[torch.dtype, np.dtype]] = {
    "F32": (torch.float32, np.dtype("<f4")), "F64": (torch.float64, np.dtype("<f8")),
    "I64": (torch.int64, np.dtype("<i8")), "I32": (torch.int32, np.dtype("<i4")),
    "U8": (torch.uint8, np.dtype("u1")), "BOOL": (torch.bool, np.dtype("?")),
}


def parse_dtype(name: str | torch.dtype) -> torch.dtype:
    """``"fp32"`` / ``"bf16"`` (or the torch dtype itself) → torch dtype; anything else is refused."""
    if isinstance(name, torch.dtype):
        if name not in DTYPES.values():
            raise ValueError(f"inference dtype must be one of {sorted(DTYPES)}, got {name}")
        return name
    if name not in DTYPES:
        raise ValueError(f"inference dtype must be one of {sorted(DTYPES)}, got {name!r}")
    return DTYPES[name]


def weights_bytes(module: nn.Module) -> int:
    """Bytes of every parameter and buffer, each storage counted once (views share one)."""
    seen: dict[int, int] = {}
    for t in [*module.parameters(), *module.buffers()]:
        st = t.untyped_storage()
        seen[st.data_ptr()] = st.nbytes()
    return sum(seen.values())


def peak_rss_bytes() -> int:
    """This process's peak resident set size (VmHWM), bytes (Linux)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmHWM in /proc/self/status")


def rss_bytes() -> int:
    """This process's current resident set size (VmRSS), bytes (Linux)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


class _SafetensorsReader:
    """Tensor-by-tensor reads of a safetensors file with ordinary file reads (no mmap)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.file = open(path, "rb")
        try:
            (n,) = struct.unpack("<Q", self.file.read(8))
            header = json.loads(self.file.read(n))
        except (struct.error, json.JSONDecodeError, UnicodeDecodeError) as exc:
            self.file.close()
            raise ValueError(f"{path} is not a readable safetensors file ({exc})") from exc
        self.data_start = 8 + n
        self.entries = {k: v for k, v in header.items() if k != "__metadata__"}

    def shape(self, name: str) -> tuple[int, ...]:
        return tuple(self.entries[name]["shape"])

    def read_into(self, name: str, dst: torch.Tensor) -> None:
        """Copy tensor `name` into `dst` (same shape; converted to dst's dtype)."""
        e = self.entries[name]
        if e["dtype"] not in _SAFETENSORS_DTYPES:
            raise ValueError(f"{self.path}: {name} has unsupported dtype {e['dtype']}")
        _, np_dtype = _SAFETENSORS_DTYPES[e["dtype"]]
        start, end = e["data_offsets"]
        self.file.seek(self.data_start + start)
        buf = bytearray(end - start)
        if self.file.readinto(buf) != len(buf):
            raise ValueError(f"{self.path}: {name} is truncated")
        src = torch.from_numpy(np.frombuffer(buf, dtype=np_dtype).reshape(e["shape"]))
        dst.copy_(src)

    def close(self) -> None:
        self.file.close()


def load_policy_for_inference(path: str | Path, device: str | torch.device = "cpu", dtype: str | torch.dtype = "fp32") -> MoFPolicy:
    """The EMA policy of a checkpoint (or run) directory, eval mode, its frame experts stored once,
    stacked, in `dtype` on `device` (see the module docstring). Refuses what `load_checkpoint` refuses."""
    from mof_core.train.checkpoint import MODEL_FILE, _verified, check_weights_match, read_checkpoint_config

    dt = parse_dtype(dtype)
    directory, config = read_checkpoint_config(path)
    model_path = _verified(directory, config, MODEL_FILE)
    from mof_core.action_space import ActionLayout
    from mof_core.normalizer import FrameNormalizer
    from mof_core.policy import build_policy
    from mof_core.policy.config import PolicyConfig
    from mof_core.train.config import RunConfig

    try:
        run_config = RunConfig.from_dict(dict(config["run"]))
        layout = ActionLayout.from_dict(config["layout"])
        normalizer = FrameNormalizer.from_dict(config["normalizer"])
        policy_config = PolicyConfig.from_dict(run_config.policy)
    except (ValueError, TypeError, KeyError) as exc:
        raise ValueError(f"checkpoint {directory}: config.json is inconsistent ({exc})") from exc
    if normalizer.layout != layout:
        raise ValueError(f"checkpoint {directory}: the normalizer's layout differs from the checkpoint's layout")
    policy = build_policy(policy_config, expert_device="meta")
    if policy.layout != layout:
        raise ValueError(f"checkpoint {directory}: its policy config builds layout {policy.layout.channel_names} "
                         f"but the checkpoint records {layout.channel_names}")
    policy.set_normalizer(normalizer)
    reader = _SafetensorsReader(model_path)
    try:
        names = {k[4:]: reader.shape(k) for k in reader.entries if k.startswith("ema/")}
        check_weights_match(policy, {k: torch.empty(s, device="meta") for k, s in names.items()},
                            f"checkpoint {directory} ({MODEL_FILE}, EMA)")
        policy.set_inference_dtype(dt, device)  # the experts' one (stacked) allocation
        policy.to(device)
        with torch.no_grad():
            for name, t in policy.state_dict().items():
                reader.read_into("ema/" + name, t)
    finally:
        reader.close()
    policy.eval()
    return policy
