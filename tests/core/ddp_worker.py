"""Worker for test_ddp.py, started by torchrun: trains a tiny policy with DDP over gloo and
writes this rank's final weights and the sample indices it drew to OUT/rank<r>.*.

    torchrun --standalone --nproc_per_node=2 tests/core/ddp_worker.py STORE OUT STEPS
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

from mof_core.data.store import EpisodeStore
from mof_core.train import loop
from mof_core.train.config import load_run_config
from mof_core.train.ddp import init_distributed, shutdown_distributed
from mof_core.train.setup import prepare_training


def main() -> int:
    store_path, out, steps = sys.argv[1], Path(sys.argv[2]), int(sys.argv[3])
    ctx = init_distributed("cpu")
    run = load_run_config("tiny:mof_moe", [f"train.steps={steps}", "train.batch_size=8", "train.num_threads=1",
                                           "train.warmup_steps=0", 'policy.lowdim_keys=["ee_left","ee_right","gripper"]'])
    setup = prepare_training(run, EpisodeStore.open(store_path), progress=False)
    init = {k: v.clone() for k, v in setup.policy.state_dict().items()}
    drawn: list[list[int]] = []
    original_next = loop.BatchStream.next

    def recording_next(self: loop.BatchStream) -> np.ndarray:
        idx = original_next(self)
        drawn.append(idx.tolist())
        return idx

    loop.BatchStream.next = recording_next  # type: ignore[method-assign]
    result = loop.train(setup.policy, setup.sampler, setup.normalizer, run, out / "run", ctx=ctx, progress=False)
    save_file({k: v.contiguous() for k, v in setup.policy.state_dict().items()}, str(out / f"rank{ctx.rank}.safetensors"))
    changed = sum(int(not torch.equal(v, init[k])) for k, v in setup.policy.state_dict().items())
    (out / f"rank{ctx.rank}.json").write_text(json.dumps({"rank": ctx.rank, "world_size": ctx.world_size,
                                                           "drawn": drawn, "changed": changed,
                                                           "final_loss": result.final_loss}))
    shutdown_distributed(ctx)
    return 0


if __name__ == "__main__":
    sys.exit(main())
