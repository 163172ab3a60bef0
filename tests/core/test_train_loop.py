"""The training loop and `mof train` / `mof eval`: learning, accumulation, seeds, data order, CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mof_core.data.sampler import SequenceSampler
from mof_core.data.store import EpisodeStore
from mof_core.data.synthetic import Fig1DatasetConfig, make_fig1_store
from mof_core.train.action_error import chunk_errors, evaluate_action_error, window_indices
from mof_core.train.checkpoint import load_policy
from mof_core.train.config import TrainConfig, apply_overrides, load_run_config
from mof_core.train.loop import BatchStream, _val_loss, epoch_permutation, to_torch_batch, train
from mof_core.train.setup import check_store_fits, prepare_training

REPO = Path(__file__).resolve().parents[2]
LOWDIM = 'policy.lowdim_keys=["ee_left","ee_right","gripper"]'


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> EpisodeStore:
    path = tmp_path_factory.mktemp("loop") / "fig1.zarr"
    return make_fig1_store(path, Fig1DatasetConfig(n_episodes=6, episode_length=24, seed=9), progress=False)


def _setup(store: EpisodeStore, config: str, overrides: list[str]):
    run = load_run_config(config, ["train.num_threads=1", "train.log_every=1", LOWDIM, *overrides])
    return run, prepare_training(run, store, progress=False)


#: A denoiser that learns this problem in a few seconds: the tiny U-Net (GroupNorm over 2
#: channels × 2 positions at its bottom) needs thousands of steps to use its input, and in 120 only
#: goes from 1.15 to ~1.0, the loss of predicting ε̂ = 0 — a drop that a loop learning nothing
#: but the output's mean also shows. A small DiT keeps its input on the residual path.
SMALL_DIT = ["policy.denoiser=dit", "policy.dit.d_model=32", "policy.dit.n_layers=2", "policy.dit.n_heads=2",
             "policy.dit.step_embed_dim=16"]


def test_loss_goes_down(store: EpisodeStore) -> None:
    run, s = _setup(store, "tiny:dp_left", ["train.steps=120", "train.batch_size=32", "train.warmup_steps=10",
                                            "train.lr=1e-3", *SMALL_DIT])
    # the objective with the noise held fixed (same seed before and after), on every window
    before = _val_loss(s.policy, s.sampler, 32, "cpu", seed=5)
    result = train(s.policy, s.sampler, s.normalizer, run, None, progress=False)
    after = _val_loss(s.policy, s.sampler, 32, "cpu", seed=5)
    losses = [h["loss"] for h in result.history]
    assert len(losses) == 120
    # ε-prediction: E‖ε‖² = 1 is what a denoiser that ignores its input gets. Learning means
    # well below it (measured: 0.99 → 0.15 fixed-noise, 1.00 → 0.15 on the training curve).
    assert before > 0.8 and after < 0.35 and after < 0.35 * before
    assert np.mean(losses[-20:]) < 0.4 * np.mean(losses[:5])


def test_gradient_accumulation_averages_micro_batches(store: EpisodeStore) -> None:
    over = ["train.steps=1", "train.warmup_steps=0", "train.batch_size=8", "train.use_ema=false", "train.seed=4"]
    run, s = _setup(store, "tiny:mof_ensemble", [*over, "train.grad_accum_steps=3"])
    init = {k: v.clone() for k, v in s.policy.state_dict().items()}
    train(s.policy, s.sampler, s.normalizer, run, None, progress=False)
    # the same step by hand: mean of the three micro-batch gradients, one AdamW step
    _, ref = _setup(store, "tiny:mof_ensemble", [*over, "train.grad_accum_steps=3"])
    ref.policy.load_state_dict(init)
    cfg = run.train
    torch.manual_seed(cfg.seed * 1_000_003)
    stream = BatchStream(len(ref.sampler), 8, cfg.seed)
    opt = torch.optim.AdamW(ref.policy.parameters(), lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)
    for _ in range(3):
        (ref.policy.compute_loss(to_torch_batch(ref.sampler.batch(stream.next()), "cpu"))["loss"] / 3).backward()
    opt.step()
    changed = 0
    for k, v in s.policy.state_dict().items():
        torch.testing.assert_close(v, ref.policy.state_dict()[k], rtol=1e-5, atol=1e-6)
        changed += int(not torch.equal(v, init[k]))
    assert changed > 0


def test_seed_decides_the_run(store: EpisodeStore) -> None:
    def weights(seed: int) -> dict[str, torch.Tensor]:
        run, s = _setup(store, "tiny:dp_base", ["train.steps=3", "train.batch_size=8", f"train.seed={seed}"])
        train(s.policy, s.sampler, s.normalizer, run, None, progress=False)
        return s.policy.state_dict()

    a, b, c = weights(1), weights(1), weights(2)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a)


def test_batch_stream_shards_epochs_and_resumes() -> None:
    n, bs = 50, 4
    ranks = [BatchStream(n, bs, seed=3, rank=r, world_size=2) for r in range(2)]
    seen = [np.concatenate([r.next() for _ in range(6)]) for r in ranks]  # 24 of the 25 per rank
    assert not set(seen[0]) & set(seen[1])
    perm = epoch_permutation(n, 3, 0).numpy()
    np.testing.assert_array_equal(seen[0], perm[0::2][:24])
    nxt = ranks[0].next()  # the short tail is dropped: a new epoch starts
    assert ranks[0].epoch == 1
    np.testing.assert_array_equal(nxt, epoch_permutation(n, 3, 1).numpy()[0::2][:4])
    again = BatchStream(n, bs, seed=3, rank=0, world_size=2, epoch=1, position=4)
    np.testing.assert_array_equal(again.next(), ranks[0].next())
    with pytest.raises(ValueError, match="fewer than batch_size"):
        BatchStream(5, 4, seed=0, world_size=2)


def test_train_config_validation_and_overrides() -> None:
    with pytest.raises(ValueError, match=r"TrainConfig\.lr"):
        TrainConfig(lr=0.0)
    with pytest.raises(ValueError, match=r"TrainConfig\.steps"):
        TrainConfig(steps=0)
    with pytest.raises(ValueError, match="betas"):
        TrainConfig(betas=(1.0, 0.9))
    with pytest.raises(ValueError, match="no field 'lrr'"):
        apply_overrides({"train": {}}, ["train.lrr=1"])
    with pytest.raises(ValueError, match=r"section\.key=value"):
        apply_overrides({}, ["lr"])
    with pytest.raises(ValueError, match="unknown config"):
        load_run_config("nonexistent_preset")
    run = load_run_config("small:dp_right", ["train.lr=5e-4", "policy.horizon=32"])
    assert run.train.lr == 5e-4 and run.policy["horizon"] == 32 and run.policy["experts"] == ["right"]
    assert TrainConfig.from_dict(TrainConfig(lr=2e-4).to_dict()) == TrainConfig(lr=2e-4)
    lowdim = load_run_config("lowdim:mof_ensemble+ortho_proj")
    assert lowdim.policy["unet"]["down_dims"] == [64, 128] and "base_pose" not in lowdim.policy["lowdim_keys"]
    assert lowdim.policy["weighting"] == "uniform" and lowdim.policy["ortho_projection"] == "gram_schmidt"


def test_store_that_does_not_fit_is_refused(store: EpisodeStore) -> None:
    from mof_core.policy.config import preset

    with pytest.raises(ValueError, match="joint_pos"):
        check_store_fits(preset("tiny", lowdim_keys=("ee_left", "ee_right", "joint_pos")), store)
    with pytest.raises(ValueError, match="layout"):
        check_store_fits(preset("tiny", layout="real"), store)
    with pytest.raises(ValueError, match="images/head"):
        check_store_fits(preset("paper"), store)


def test_chunk_errors_are_metres_and_radians() -> None:
    from mof_core.action_space import ActionLayout
    from mof_core.data.pose_channels import poses_to_action
    from mof_core.rotation import axis_angle_to_matrix

    layout = ActionLayout.bimanual()
    pose = np.eye(4)
    moved = np.eye(4)
    moved[:3, :3] = axis_angle_to_matrix(np.array([0.0, 0.3, 0.0]))
    moved[:3, 3] = [0.03, 0.04, 0.0]
    target = poses_to_action(layout, [pose[None], pose[None]], np.zeros((1, 2)))
    pred = poses_to_action(layout, [moved[None], pose[None]], np.full((1, 2), 0.5))
    err = chunk_errors(pred, target, layout)
    np.testing.assert_allclose(err["pos"][0], [0.05, 0.0], atol=1e-12)
    np.testing.assert_allclose(err["rot"][0], [0.3, 0.0], atol=1e-6)
    np.testing.assert_allclose(err["grip"][0], [0.5, 0.5])
    pred[0, 3:6] *= 2.0  # Gram-Schmidt ignores the scale of the first column
    np.testing.assert_allclose(chunk_errors(pred, target, layout)["rot"][0], [0.3, 0.0], atol=1e-6)


def test_mof_train_and_mof_eval_command_lines(store: EpisodeStore, tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "mof_core.cli", "train", "tiny:mof_moe", "--data", str(store.path), "--out", str(out),
           "--steps", "3", "--seed", "2", "--no-progress", "--set", "train.batch_size=8", "--set", LOWDIM,
           "--set", "train.num_threads=1"]
    done = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["steps"] == 3 and np.isfinite(summary["final_loss"]) and (out / "latest" / "config.json").exists()
    saved = json.loads((out / "latest" / "config.json").read_text())
    assert saved["run"]["train"]["seed"] == 2 and saved["run"]["policy"]["weighting"] == "router"
    # resume to 5 steps
    done = subprocess.run([*cmd[:cmd.index("--steps")], "--steps", "5", "--resume", "--no-progress"], env=env, cwd=REPO,
                          capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.strip().splitlines()[-1])["steps"] == 5
    done = subprocess.run([sys.executable, "-m", "mof_core.cli", "eval", str(out), "--data", str(store.path),
                           "--episodes", "4:6", "--max-windows", "8", "--json"], env=env, cwd=REPO, capture_output=True,
                          text=True, timeout=180)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["step"] == 5 and result["n_windows"] == 8 and result["episodes"] == [4, 6]
    # the numbers are those of the saved weights on the chosen windows: the same evaluation in this
    # process, from the checkpoint, agrees (a CLI that evaluated other episodes or windows, the
    # raw instead of the EMA weights, or another checkpoint would not)
    policy = load_policy(out)
    cfg = policy.config
    sampler = SequenceSampler(store, n_obs_steps=cfg.n_obs_steps, horizon=cfg.horizon, keys=cfg.obs_keys, episodes=[4, 5])
    expected = evaluate_action_error(policy, sampler, window_indices(len(sampler), 8), seed=0)
    assert result["position_error_m"] == pytest.approx(expected.position_error_m, rel=1e-4)
    assert result["rotation_error_rad"] == pytest.approx(expected.rotation_error_rad, rel=1e-4)
    assert result["per_arm_position_error_m"] == pytest.approx(expected.per_arm_position_error_m, rel=1e-4)
    other = SequenceSampler(store, n_obs_steps=cfg.n_obs_steps, horizon=cfg.horizon, keys=cfg.obs_keys, episodes=[0, 1])
    elsewhere = evaluate_action_error(policy, other, window_indices(len(other), 8), seed=0)
    assert abs(elsewhere.position_error_m - expected.position_error_m) > 1e-4  # the comparison can tell
    bad = subprocess.run([sys.executable, "-m", "mof_core.cli", "train", "tiny", "--data", str(tmp_path / "none.zarr"),
                          "--out", str(tmp_path / "x"), "--no-progress"], env=env, cwd=REPO, capture_output=True,
                         text=True, timeout=120)
    assert bad.returncode != 0 and "does not exist" in bad.stderr


def test_normalizer_position_scale_switch_reaches_the_normalizer(store: EpisodeStore) -> None:
    with pytest.raises(ValueError, match="normalizer_position_scale"):
        TrainConfig(normalizer_position_scale="per_axis")
    scales = {}
    for mode in ("per_frame", "shared", "canonical"):
        _, setup = _setup(store, "tiny", [f"train.normalizer_position_scale={mode}"])
        scales[mode] = dict(setup.normalizer.position_scale)
    _, fixed = _setup(store, "tiny", ["train.normalizer_position_scale_m=0.5"])
    assert set(fixed.normalizer.position_scale.values()) == {0.5}
    with pytest.raises(ValueError, match="normalizer_position_scale_m"):
        TrainConfig(normalizer_position_scale_m=-1.0)
    # Fig. 1 data: targets fixed in the left frame, spread in the base frame, so the per-frame
    # scales differ; the shared mode gives every frame the same one.
    assert len(set(scales["shared"].values())) == 1
    assert len({round(v, 9) for v in scales["per_frame"].values()}) > 1
    # canonical: the tiny preset's canonical (base_rel) own scale, in every frame
    assert set(scales["canonical"].values()) == {scales["per_frame"]["base_rel"]}
