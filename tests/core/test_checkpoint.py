"""Checkpoints: new-process round trip, exact resume, and refusal of corrupt or mismatched ones."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mof_core.data.sampler import SequenceSampler
from mof_core.data.store import EpisodeStore
from mof_core.data.synthetic import Fig1DatasetConfig, make_fig1_store
from mof_core.train.checkpoint import MODEL_FILE, OPTIMIZER_FILE, config_sha256, load_checkpoint, load_policy
from mof_core.train.config import load_run_config
from mof_core.train.loop import train
from mof_core.train.setup import prepare_training

REPO = Path(__file__).resolve().parents[2]
OVERRIDES = ["train.batch_size=8", "train.warmup_steps=0", "train.log_every=2", "train.num_threads=1",
             'policy.lowdim_keys=["ee_left","ee_right","gripper"]']


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> EpisodeStore:
    path = tmp_path_factory.mktemp("ckpt") / "fig1.zarr"
    return make_fig1_store(path, Fig1DatasetConfig(n_episodes=4, episode_length=20, seed=5), progress=False)


def _train(store: EpisodeStore, out: Path, steps: int, config: str = "tiny:mof_moe", stop_after: int | None = None,
           resume=None):
    run = load_run_config(config, [*OVERRIDES, f"train.steps={steps}"])
    setup = prepare_training(run, store, resume=resume, progress=False)
    return train(setup.policy, setup.sampler, setup.normalizer, run, out, resume=resume, progress=False,
                 stop_after=stop_after)


@pytest.fixture(scope="module")
def checkpoint(store: EpisodeStore, tmp_path_factory: pytest.TempPathFactory) -> Path:
    result = _train(store, tmp_path_factory.mktemp("run"), steps=3)
    assert result.checkpoint is not None
    return result.checkpoint


def _obs(store: EpisodeStore, policy) -> dict[str, torch.Tensor]:
    cfg = policy.config
    sampler = SequenceSampler(store, n_obs_steps=cfg.n_obs_steps, horizon=cfg.horizon, keys=cfg.obs_keys)
    batch = sampler.batch(np.arange(0, len(sampler), max(1, len(sampler) // 4))[:4])
    return {k: torch.from_numpy(batch[k]).float() for k in cfg.obs_keys}


def test_new_process_samples_the_same_actions(store: EpisodeStore, checkpoint: Path, tmp_path: Path) -> None:
    torch.set_num_threads(1)
    policy = load_policy(checkpoint, "cpu")
    obs = _obs(store, policy)
    np.savez(tmp_path / "obs.npz", **{k: v.numpy() for k, v in obs.items()})
    mine = policy.predict_action(obs, generator=torch.Generator().manual_seed(123)).actions
    script = (
        "import sys, numpy as np, torch\n"
        "torch.set_num_threads(1)\n"
        "from mof_core.train.checkpoint import load_policy\n"
        "p = load_policy(sys.argv[1], 'cpu')\n"
        "obs = {k: torch.from_numpy(v) for k, v in np.load(sys.argv[2]).items()}\n"
        "out = p.predict_action(obs, generator=torch.Generator().manual_seed(123))\n"
        "np.save(sys.argv[3], out.actions.numpy())\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    subprocess.run([sys.executable, "-c", script, str(checkpoint), str(tmp_path / "obs.npz"), str(tmp_path / "a.npy")],
                   check=True, env=env, cwd=REPO, timeout=120)
    theirs = torch.from_numpy(np.load(tmp_path / "a.npy"))
    torch.testing.assert_close(theirs, mine, rtol=0, atol=1e-6)
    other = policy.predict_action(obs, generator=torch.Generator().manual_seed(124)).actions
    assert (other - mine).abs().max() > 1e-3  # the seed matters, so equality above is not vacuous
    # the EMA weights, not the raw ones, are what inference loads
    loaded = load_checkpoint(checkpoint)
    assert any(not torch.equal(loaded.ema_weights[k], loaded.raw_weights[k]) for k in loaded.raw_weights)
    for k, v in policy.state_dict().items():
        torch.testing.assert_close(v, loaded.ema_weights[k], rtol=0, atol=0)


def test_resume_is_bitwise_the_uninterrupted_run(store: EpisodeStore, tmp_path: Path) -> None:
    straight = _train(store, tmp_path / "straight", steps=4)
    _train(store, tmp_path / "resumed", steps=4, stop_after=2)
    resume = load_checkpoint(tmp_path / "resumed", for_resume=True)
    assert resume.train_state is not None and resume.train_state.step == 2
    resumed = _train(store, tmp_path / "resumed", steps=4, resume=resume)
    a, b = load_checkpoint(straight.checkpoint), load_checkpoint(resumed.checkpoint)
    for k in a.raw_weights:
        assert torch.equal(a.raw_weights[k], b.raw_weights[k]), k
        assert torch.equal(a.ema_weights[k], b.ema_weights[k]), k
    assert a.config["train_state"] == b.config["train_state"]


def _copy(checkpoint: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(checkpoint, dst)
    return dst


def test_corrupt_weights_are_refused(checkpoint: Path, tmp_path: Path) -> None:
    ckpt = _copy(checkpoint, tmp_path)
    data = bytearray((ckpt / MODEL_FILE).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (ckpt / MODEL_FILE).write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"model\.safetensors is corrupt"):
        load_policy(ckpt)


def test_corrupt_optimizer_state_is_refused_for_resume_only(checkpoint: Path, tmp_path: Path) -> None:
    ckpt = _copy(checkpoint, tmp_path)
    (ckpt / OPTIMIZER_FILE).write_bytes(b"garbage")
    load_policy(ckpt)  # inference does not need the optimizer state
    with pytest.raises(ValueError, match=r"optimizer\.safetensors is corrupt"):
        load_checkpoint(ckpt, for_resume=True)


def test_missing_and_malformed_are_refused(checkpoint: Path, tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_policy(tmp_path / "nowhere")
    ckpt = _copy(checkpoint, tmp_path)
    (ckpt / MODEL_FILE).unlink()
    with pytest.raises(FileNotFoundError, match=r"model\.safetensors is missing"):
        load_policy(ckpt)
    shutil.rmtree(ckpt)
    ckpt = _copy(checkpoint, tmp_path)
    (ckpt / "config.json").write_text("{ not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_policy(ckpt)
    (ckpt / "config.json").write_text(json.dumps({"format": "mof-checkpoint", "schema_version": 42}))
    with pytest.raises(ValueError, match="schema version 42"):
        load_policy(ckpt)


def test_config_that_does_not_match_the_weights_is_refused(checkpoint: Path, tmp_path: Path) -> None:
    ckpt = _copy(checkpoint, tmp_path)
    config = json.loads((ckpt / "config.json").read_text())
    config["run"]["policy"]["unet"]["down_dims"] = [16, 32, 128]
    config["config_sha256"] = config_sha256(config)  # re-sealed: the weight check is what is tested
    (ckpt / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="shape mismatch"):
        load_policy(ckpt)
    config["run"]["policy"]["unet"]["down_dims"] = [16, 32, 64]
    config["run"]["policy"]["weighting"] = "uniform"  # no router: the file has tensors the policy lacks
    config["config_sha256"] = config_sha256(config)
    (ckpt / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="unexpected"):
        load_policy(ckpt)


def test_edited_config_is_refused_but_reformatting_is_not(checkpoint: Path, tmp_path: Path) -> None:
    """config.json is covered by its own sha256: a changed value (horizon 16 → 32) is refused."""
    ckpt = _copy(checkpoint, tmp_path)
    config = json.loads((ckpt / "config.json").read_text())
    (ckpt / "config.json").write_text(json.dumps(config, indent=4))  # same content, other bytes: loads
    assert load_policy(ckpt).config.horizon == config["run"]["policy"]["horizon"]
    config["run"]["policy"]["horizon"] *= 2
    (ckpt / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True))
    with pytest.raises(ValueError, match=r"config\.json was edited or is corrupt \(sha256"):
        load_policy(ckpt)
    del config["config_sha256"]
    (ckpt / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match=r"config\.json records no sha256 of itself"):
        load_policy(ckpt)



def test_a_checkpoint_trained_with_objects_declares_and_requires_them(store: EpisodeStore, tmp_path: Path) -> None:
    # A store with one object (its pose: a rigid transform that moves with the episode), a run
    # with policy.objects=["tray"]: the checkpoint's config carries the objects, the loaded policy
    # normalizes them with its normalizer, and an observation without them is refused by name.
    with_objects = EpisodeStore.create(tmp_path / "objects.zarr", store.layout, cameras=(), objects=("tray",))
    for i in range(store.n_episodes):
        ep = store.episode(i)
        tray = ep["ee_right"].copy()
        tray[:, :3, 3] += np.array([0.2, 0.0, -0.1], dtype=np.float32)
        with_objects.add_episode({**ep, "objects/tray": tray}, seed=i)
    run = load_run_config("tiny:mof_moe", [*OVERRIDES, "train.steps=2", 'policy.objects=["tray"]'])
    setup = prepare_training(run, with_objects, progress=False)
    result = train(setup.policy, setup.sampler, setup.normalizer, run, tmp_path / "run", progress=False)
    assert result.checkpoint is not None
    policy = load_policy(result.checkpoint, "cpu")
    assert policy.config.objects == ("tray",) and policy.obs_encoder.normalizer == policy.normalizer
    obs = _obs(with_objects, policy)
    assert "objects/tray" in obs
    assert policy.predict_action(obs).actions.shape[1:] == (policy.config.horizon, 20)
    with pytest.raises(ValueError, match="missing 'objects/tray'"):
        policy.predict_action({k: v for k, v in obs.items() if k != "objects/tray"})
    with pytest.raises(ValueError, match=r"lacks the observation keys \['objects/tray'\]"):
        prepare_training(run, store, progress=False)  # a store without the object


@pytest.mark.parametrize(("saved_by", "resumed_by"), [("foreach", "fused"), ("fused", "foreach")])
def test_optimizer_state_moves_between_update_implementations(saved_by: str, resumed_by: str) -> None:
    """The optimizer's moments and step count survive a checkpoint exactly; whether the update
    runs fused or foreach is the live optimizer's choice (a foreach-era checkpoint resumes in the
    fused optimizer the loop now builds), and both take the same next step to round-off."""
    from mof_core.train.checkpoint import optimizer_from_tensors, optimizer_to_tensors

    torch.manual_seed(0)
    params = [torch.nn.Parameter(torch.randn(5, 3)), torch.nn.Parameter(torch.randn(7))]
    saved = torch.optim.AdamW(params, lr=1e-2, **{saved_by: True})  # type: ignore[arg-type]
    for _ in range(3):
        for p in params:
            p.grad = torch.randn_like(p)
        saved.step()
    tensors, groups = optimizer_to_tensors(saved)
    tensors = {k: v.clone() for k, v in tensors.items()}  # as read from disk: no memory shared with `saved`
    copies = [torch.nn.Parameter(p.detach().clone()) for p in params]
    resumed = torch.optim.AdamW(copies, lr=1e-2, **{resumed_by: True})  # type: ignore[arg-type]
    optimizer_from_tensors(resumed, tensors, groups)
    group = resumed.param_groups[0]
    assert bool(group.get(resumed_by)) and not group.get(saved_by)
    for p, q in zip(params, copies):
        for key in ("exp_avg", "exp_avg_sq", "step"):
            torch.testing.assert_close(resumed.state[q][key].float(), saved.state[p][key].float(), rtol=0, atol=0)
    grads = [torch.randn_like(p) for p in params]
    for opt, ps in ((saved, params), (resumed, copies)):
        for p, g in zip(ps, grads):
            p.grad = g.clone()
        opt.step()
    for p, q in zip(params, copies):
        torch.testing.assert_close(q, p, rtol=1e-6, atol=1e-7)
