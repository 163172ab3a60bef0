"""DDP over gloo with torchrun: 2 CPU processes train one tiny policy and stay in lockstep."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file

from mof_core.data.synthetic import Fig1DatasetConfig, make_fig1_store

REPO = Path(__file__).resolve().parents[2]


def test_two_gloo_ranks_have_identical_weights_after_training(tmp_path: Path) -> None:
    store = make_fig1_store(tmp_path / "fig1.zarr", Fig1DatasetConfig(n_episodes=4, episode_length=20, seed=1),
                            progress=False)
    out = tmp_path / "out"
    out.mkdir()
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           str(REPO / "tests" / "core" / "ddp_worker.py"), str(store.path), str(out), "3"]
    proc = subprocess.Popen(cmd, env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        output, _ = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, output
    w0, w1 = load_file(str(out / "rank0.safetensors")), load_file(str(out / "rank1.safetensors"))
    assert set(w0) == set(w1)
    for k in w0:
        assert torch.equal(w0[k], w1[k]), f"{k} differs between ranks"
    info = [json.loads((out / f"rank{r}.json").read_text()) for r in range(2)]
    assert [i["world_size"] for i in info] == [2, 2]
    assert info[0]["changed"] > 0  # the weights moved: the equality is not the initial state's
    # each rank trained on its own shard of the data
    for a, b in zip(info[0]["drawn"], info[1]["drawn"]):
        assert not set(a) & set(b)
    # the logged loss is the mean over ranks: the same number on both
    assert info[0]["final_loss"] == info[1]["final_loss"]
    # only rank 0 writes checkpoints
    assert (out / "run" / "latest" / "config.json").exists()
