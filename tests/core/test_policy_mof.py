"""The MoF policy: API contract, loss decomposition, exact equivalences and equivariance, training."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mof_core.action_space import ActionLayout
from mof_core.frames import transform_state
from mof_core.policy import PolicyConfig, PolicyOutput, build_policy, preset
from mof_core.policy.config import PRESETS, VARIANTS, with_variant
from tests.core.policy_helpers import fit_normalizer, make_batch, obs_of, random_poses

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def perturb_(policy: torch.nn.Module, std: float = 0.05, seed: int = 0) -> torch.nn.Module:
    """Move every weight off its initialization (zero-initialised router heads would make two
    execution paths agree trivially)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(torch.randn(p.shape, generator=g) * std)
    return policy


def ready(config: PolicyConfig, seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    policy = build_policy(config)
    policy.set_normalizer(fit_normalizer(config))
    return policy


def test_api_shapes_modes_and_loss_decomposition() -> None:
    cfg = preset("tiny")
    policy = ready(cfg)
    batch = make_batch(cfg, 6)
    with torch.no_grad():
        losses = policy.compute_loss(batch, generator=torch.Generator().manual_seed(0))
    assert set(losses) == {"loss", "loss_mix", "loss_aux"}
    assert float(losses["loss_aux"]) > 0 and float(losses["loss_mix"]) > 0
    # λ is the weight of L_aux: the same weights with 3λ add 2λ·L_aux, and L_mix does not move
    tripled = ready(cfg.replace(lambda_aux=3 * cfg.lambda_aux))
    tripled.load_state_dict(policy.state_dict())
    with torch.no_grad():
        losses3 = tripled.compute_loss(batch, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(losses3["loss_mix"], losses["loss_mix"]) and torch.allclose(losses3["loss_aux"], losses["loss_aux"])
    assert torch.allclose(losses3["loss"] - losses["loss"], 2 * cfg.lambda_aux * losses["loss_aux"], rtol=1e-5)
    out = policy.predict_action(obs_of(batch), generator=torch.Generator().manual_seed(0))
    assert isinstance(out, PolicyOutput)
    assert out.actions.shape == (6, cfg.horizon, 20) and out.actions.dtype == torch.float32
    assert out.router_weights.shape == (6, cfg.scheduler.num_inference_steps, 4)
    assert torch.allclose(out.router_weights.sum(-1), torch.ones(6, cfg.scheduler.num_inference_steps), atol=1e-6)
    assert out.expert_names == ("base_rel", "left", "right", "rel_traj") and out.mode == "router"
    assert policy.expert_names == out.expert_names and policy.layout == ActionLayout.bimanual()
    assert policy.config.obs_keys == ("ee_left", "ee_right", "gripper", "base_pose")
    # a trained (here: perturbed) router weighs the experts per observation and per denoising
    # step; the ensemble, given the same weights, stays uniform whatever they are
    trained = perturb_(ready(cfg), std=0.3, seed=1)
    w = trained.predict_action(obs_of(batch), generator=torch.Generator().manual_seed(0)).router_weights
    assert torch.allclose(w.sum(-1), torch.ones(6, cfg.scheduler.num_inference_steps), atol=1e-6) and bool((w >= 0).all())
    assert (w[0] - w[1]).abs().max() > 1e-3 and (w[:, 0] - w[:, -1]).abs().max() > 1e-3
    ens = ready(with_variant(cfg, "mof_ensemble"))
    ens.load_state_dict(trained.state_dict(), strict=False)
    ens_out = ens.predict_action(obs_of(batch))
    assert ens_out.mode == "uniform" and torch.equal(ens_out.router_weights, torch.full_like(ens_out.router_weights, 0.25))
    # the same seed gives the same chunk; the chunk is finite and the grippers stay readable
    again = policy.predict_action(obs_of(batch), generator=torch.Generator().manual_seed(0))
    assert torch.equal(out.actions, again.actions) and bool(torch.isfinite(out.actions).all())


@pytest.mark.parametrize("variant", [None, "canonical_left"])  # ortho projections: test_ortho_projection.py
def test_experts_that_predict_the_noise_in_their_frame_have_zero_loss(variant: str | None, monkeypatch) -> None:
    """Oracle experts: each predicts the training noise ε expressed in its own frame. Taken back to
    the canonical frame and fused with any weights on the simplex, that is ε again, so L_mix = 0
    and L_aux = 0. Wrong frame maps (𝐓 instead of 𝐓⁻¹ on the way back), weights off the simplex or
    a fusion over the wrong axis leave L_mix > 0; the untouched experts' loss shows the bar is real."""
    import mof_core.policy.mof as mof_module

    cfg = preset("tiny", variant)
    policy = perturb_(ready(cfg), std=0.3, seed=3)  # a router far from uniform
    batch = make_batch(cfg, 4, seed=2)
    seen: dict[str, object] = {}
    sample_noise = mof_module.sample_training_noise

    def capture_noise(*args, **kwargs):  # type: ignore[no-untyped-def]
        seen["noise"] = sample_noise(*args, **kwargs)
        return seen["noise"]

    expert_inputs = policy._expert_inputs

    def capture_plan(x_k, plan):  # type: ignore[no-untyped-def]
        seen["plan"] = plan
        return expert_inputs(x_k, plan)

    def oracle(inputs, k, cond, execution):  # type: ignore[no-untyped-def]
        return seen["plan"].noises_to_experts(seen["noise"][1])  # type: ignore[attr-defined,index]

    monkeypatch.setattr(mof_module, "sample_training_noise", capture_noise)
    monkeypatch.setattr(policy, "_expert_inputs", capture_plan)
    with torch.no_grad():
        real = policy.compute_loss(batch, generator=torch.Generator().manual_seed(0))
        monkeypatch.setattr(policy, "expert_predictions", oracle)
        perfect = policy.compute_loss(batch, generator=torch.Generator().manual_seed(0))
    assert float(real["loss_mix"]) > 0.05
    assert float(perfect["loss_mix"]) < 1e-9 and float(perfect["loss_aux"]) < 1e-9


def test_mean_aux_reduction_is_the_sum_over_the_number_of_experts() -> None:
    """aux_reduction "mean" (the authors' code) divides the paper's Σ_m by E on the same batch,
    noise and weights; L_mix does not move and the total is L_mix + λ·L_aux of each reduction."""
    cfg = preset("tiny", lambda_aux=2.0)
    total = ready(cfg)
    mean = ready(cfg.replace(aux_reduction="mean"))
    mean.load_state_dict(total.state_dict())
    batch = make_batch(cfg, 5, seed=6)
    with torch.no_grad():
        s = total.compute_loss(batch, generator=torch.Generator().manual_seed(1))
        m = mean.compute_loss(batch, generator=torch.Generator().manual_seed(1))
    n = len(cfg.experts)
    assert n == 4 and float(s["loss_aux"]) > 0.1
    assert torch.allclose(m["loss_aux"], s["loss_aux"] / n, rtol=1e-6)
    assert torch.equal(m["loss_mix"], s["loss_mix"])
    for losses in (s, m):
        assert torch.allclose(losses["loss"], losses["loss_mix"] + 2.0 * losses["loss_aux"], rtol=1e-6)
    assert cfg.aux_reduction == "sum"  # the paper's formula is the default
    with pytest.raises(ValueError, match="aux_reduction must be one of"):
        cfg.replace(aux_reduction="average")


def test_no_aux_and_float64_observations() -> None:
    cfg = with_variant(preset("tiny"), "no_aux")
    policy = ready(cfg)
    batch = make_batch(cfg, 4, dtype=torch.float64)  # the policy runner hands float64 proprioception
    with torch.no_grad():
        losses = policy.compute_loss(batch)
    assert float(losses["loss_aux"]) == 0.0 and torch.equal(losses["loss"], losses["loss_mix"])
    assert policy.predict_action(obs_of(batch)).actions.dtype == torch.float32


@pytest.mark.parametrize("variant", [None, "mof_ensemble", "ortho_proj", "canonical_left", "same_frame_ensemble"])
def test_batched_experts_equal_the_loop(variant: str | None) -> None:
    cfg = preset("tiny", variant)
    policy = perturb_(ready(cfg))
    batch = make_batch(cfg, 3, seed=4)
    outs = {ex: policy.predict_action(obs_of(batch), generator=torch.Generator().manual_seed(2), execution=ex)
            for ex in ("loop", "batched")}
    assert outs["loop"].actions.abs().max() > 0.1
    assert (outs["loop"].actions - outs["batched"].actions).abs().max() <= 1e-4
    assert (outs["loop"].router_weights - outs["batched"].router_weights).abs().max() <= 1e-5
    if variant is None:  # a perturbed router is not uniform and changes over the steps
        w = outs["batched"].router_weights
        assert (w - 0.25).abs().max() > 1e-3 and (w[:, 0] - w[:, -1]).abs().max() > 1e-5
    losses = {}
    for ex in ("loop", "batched", "grouped"):
        with torch.no_grad():
            losses[ex] = policy.compute_loss(batch, generator=torch.Generator().manual_seed(3), execution=ex)
    for ex in ("batched", "grouped"):
        for k in ("loss_mix", "loss_aux"):
            assert abs(float(losses["loop"][k]) - float(losses[ex][k])) <= 1e-4 * (1 + abs(float(losses["loop"][k])))
    # training's default is the grouped path, with the same gradients as the loop
    assert policy.training_execution() == "grouped"
    grads = {}
    for ex in ("loop", None):
        policy.zero_grad()
        policy.compute_loss(batch, generator=torch.Generator().manual_seed(3), execution=ex)["loss"].backward()
        grads[ex] = [p.grad.clone() for p in policy.denoisers.parameters() if p.grad is not None]
    assert len(grads[None]) == len(grads["loop"]) == len(list(policy.denoisers.parameters()))
    for a, b in zip(grads[None], grads["loop"], strict=True):
        assert (a - b).abs().max() <= 1e-4 * max(1.0, float(b.abs().max()))


def _rigid(seed: int) -> torch.Tensor:
    return torch.tensor(random_poses(np.random.default_rng(seed), 1, spread=1.0, centre=(0.3, -0.2, 0.1))[0], dtype=torch.float32)


def test_ee_attached_experts_are_equivariant_to_moving_the_whole_scene() -> None:
    # With experts whose frames ride on the end-effectors (left, right, rel_traj with left-frame
    # proprioception) and a left canonical frame, everything an expert sees is invariant when the
    # whole scene moves by a rigid G in the base frame; the chunk in the base frame must then move
    # by exactly G: a(G·obs) = 𝒯_G(a(obs)) for the same noise. The base moves between the
    # observation steps (random odometry), so G, a motion in the newest base frame, acts on the
    # poses of step s (in that step's base frame) as A_s⁻¹ G A_s with A_s = (ᵒT_b,N)⁻¹ ᵒT_b,s.
    # The object poses move with the scene, so the objects are part of what must be invariant.
    cfg = preset("tiny").replace(experts=("left", "right", "rel_traj"), canonical="left", objects=("tray", "cup"),
                                 lowdim_keys=("ee_left", "ee_right", "gripper"), proprio_frame_override={"rel_traj": "left"})
    policy = perturb_(ready(cfg))
    batch = make_batch(cfg, 2, seed=7)
    obs = obs_of(batch)
    G = _rigid(11)
    A = torch.linalg.inv(obs["base_pose"][:, -1:]) @ obs["base_pose"]
    G_s = torch.linalg.inv(A) @ G @ A
    assert (G_s[:, 0] - G).abs().max() > 0.05  # the base did move: the per-step G differs
    moved = dict(obs)
    for key in ("ee_left", "ee_right", "objects/tray", "objects/cup"):
        moved[key] = G_s @ obs[key]
    a = policy.predict_action(obs, generator=torch.Generator().manual_seed(5)).actions
    b = policy.predict_action(moved, generator=torch.Generator().manual_seed(5)).actions
    expected = transform_state(a, G.expand(2, 2, 4, 4), policy.layout)
    assert (b - expected).abs().max() < 2e-4
    assert (b - a).abs().max() > 0.1  # G really moved the scene
    # a base-frame expert is not invariant: the same test must fail for it (the test can fail)
    base_cfg = cfg.replace(experts=("base", "left"), canonical="base", proprio_frame_override={})
    base_policy = perturb_(ready(base_cfg))
    a = base_policy.predict_action(obs, generator=torch.Generator().manual_seed(5)).actions
    b = base_policy.predict_action(moved, generator=torch.Generator().manual_seed(5)).actions
    assert (b - transform_state(a, G.expand(2, 2, 4, 4), base_policy.layout)).abs().max() > 1e-2


def test_visual_features_are_shared_and_proprioception_is_per_expert() -> None:
    cfg = preset("tiny").replace(vision={"cameras": [{"name": "head", "crop": [76, 76]}], "feature_dim": 8})
    policy = ready(cfg).eval()
    batch = make_batch(cfg, 2)
    cond, router_cond, _ = policy.conditioning(obs_of(batch))
    e, b, _ = cond.shape
    per_step = cond.view(e, b, cfg.n_obs_steps, -1)
    vis = per_step[..., :8]
    assert all(torch.equal(vis[0], vis[i]) for i in range(1, e))
    prop = per_step[..., 8:]
    assert (prop[1] - prop[0]).abs().max() > 1e-2  # left vs base_rel proprioception differ
    assert torch.equal(prop[0], prop[3])  # base_rel and rel_traj share base-frame proprioception (App. B.2)
    assert router_cond is not None and torch.equal(router_cond, cond[0])  # canonical base_rel
    out = policy.predict_action(obs_of(batch))
    assert out.actions.shape == (2, cfg.horizon, 20)
    losses = policy.compute_loss(batch)
    losses["loss"].backward()
    assert policy.obs_encoder.image_encoders["head"].backbone.conv1.weight.grad is not None


def test_bad_input_is_refused_with_its_name() -> None:
    cfg = preset("tiny")
    policy = build_policy(cfg)
    batch = make_batch(cfg, 2)
    with pytest.raises(ValueError, match="set_normalizer"):
        policy.predict_action(obs_of(batch))
    norm = fit_normalizer(cfg)
    policy.set_normalizer(norm)
    obs = obs_of(batch)
    with pytest.raises(ValueError, match="'gripper'"):
        policy.predict_action({k: v for k, v in obs.items() if k != "gripper"})
    with pytest.raises(ValueError, match="'ee_left'"):
        policy.predict_action({**obs, "ee_left": obs["ee_left"][:, :1]})
    bad = obs["gripper"].clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        policy.predict_action({**obs, "gripper": bad})
    with pytest.raises(ValueError, match=r"batch\['action'\]"):
        policy.compute_loss({**batch, "action": batch["action"][:, :-1]})
    lacking = fit_normalizer(cfg.replace(experts=("left",), canonical="left", method="dp", weighting="single"))
    with pytest.raises(ValueError, match="lacks frames"):
        build_policy(cfg).set_normalizer(lacking)
    hand = fit_normalizer(cfg.replace(layout="bimanual_hand"))
    with pytest.raises(ValueError, match="layout"):
        build_policy(cfg).set_normalizer(hand)


def test_gradient_descent_fits_a_batch_through_router_experts_and_encoder() -> None:
    # L_mix + L_aux is differentiable end to end: on one batch with fixed noise and steps, a few
    # AdamW steps must cut the loss; every trainable part (experts, router) receives gradient.
    cfg = preset("tiny").replace(horizon=8)
    policy = ready(cfg, seed=1)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-2)
    batch = make_batch(cfg, 8, seed=3)
    losses = []
    for _ in range(25):
        loss = policy.compute_loss(batch, generator=torch.Generator().manual_seed(0))["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.5 * losses[0]
    assert policy.router is not None and policy.router.head.weight.grad.abs().sum() > 0
    assert all(d.final_conv[1].weight.grad.abs().sum() > 0 for d in policy.denoisers)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_config_json_round_trip_for_every_preset_and_variant(name: str) -> None:
    base = preset(name)
    for cfg in [base, *[with_variant(base, v) for v in VARIANTS if not (v.startswith("without_") and v[8:] not in base.experts)
                        and not (v.startswith("canonical_") and v[10:] == base.canonical)]]:
        back = PolicyConfig.from_json(cfg.to_json())
        assert back == cfg, cfg.name


def test_config_validation_names_the_field() -> None:
    with pytest.raises(ValueError, match="unknown frame"):
        PolicyConfig(experts=("left", "elbow"))
    with pytest.raises(ValueError, match="horizon"):
        PolicyConfig(horizon=10)
    with pytest.raises(ValueError, match="unknown PolicyConfig keys"):
        PolicyConfig.from_dict({"horizn": 16})
    with pytest.raises(ValueError, match="unknown unet keys"):
        PolicyConfig.from_dict({"unet": {"down_dim": [8, 16]}})
    with pytest.raises(ValueError, match="lowdim_keys must include"):
        PolicyConfig(lowdim_keys=("gripper",))
    with pytest.raises(ValueError, match="weighting"):
        PolicyConfig(method="dp", experts=("base",), canonical="base", weighting="router")
    with pytest.raises(ValueError, match="unknown frame 'elbow'"):
        with_variant(preset("tiny"), "dp_elbow")
    with pytest.raises(ValueError, match="unknown variant"):
        with_variant(preset("tiny"), "best")


def test_paper_and_real_presets_match_the_appendix() -> None:
    paper = preset("paper")
    assert paper.unet.down_dims == (256, 512, 1024) and paper.unet.step_embed_dim == 128
    assert paper.unet.kernel_size == 5 and paper.unet.n_groups == 8 and paper.horizon == 16
    assert (paper.scheduler.num_train_timesteps, paper.scheduler.num_inference_steps) == (50, 16)
    assert [c.name for c in paper.vision.cameras] == ["head", "left_wrist", "right_wrist"]
    assert all(c.crop == (76, 76) for c in paper.vision.cameras) and paper.router_hidden == 512
    assert paper.experts == ("base_rel", "left", "right", "rel_traj") and paper.canonical == "base_rel"
    real = preset("real")
    assert real.denoiser == "dit" and real.action_layout.dim == 23 and real.horizon == 32
    assert real.experts == ("left", "right", "rel_traj") and real.canonical == "left"
    assert real.scheduler.num_train_timesteps == 100 and real.scheduler.beta_schedule == "squaredcos_cap_v2"
    assert real.pointcloud.enabled and real.pointcloud.n_points == 512
    assert [(c.name, c.resize) for c in real.vision.cameras] == [
        ("head", (224, 224)), ("left_wrist", (96, 96)), ("right_wrist", (96, 96))]
    with torch.device("meta"):  # structure only
        policy = build_policy(paper)
    counts = policy.parameter_counts()
    assert 69e6 < counts["per_expert"] < 70e6 and counts["experts"] == 4 * counts["per_expert"]


def test_reduced_real_config_runs_dit_pointcloud_and_look_at_point() -> None:
    cfg = preset("real").replace(
        vision={"cameras": []}, dit={"d_model": 32, "n_layers": 2, "n_heads": 4, "step_embed_dim": 16},
        pointcloud={"enabled": True, "n_points": 32, "feature_dim": 16, "hidden": [16, 32]},
        horizon=8, n_action_steps=4, router_hidden=32, scheduler={"num_train_timesteps": 100, "num_inference_steps": 4},
    )
    policy = perturb_(ready(cfg))
    batch = make_batch(cfg, 2, n_points=40)
    losses = policy.compute_loss(batch)
    losses["loss"].backward()
    assert policy.obs_encoder.point_encoder.proj.weight.grad is not None
    outs = {ex: policy.predict_action(obs_of(batch), generator=torch.Generator().manual_seed(0), execution=ex)
            for ex in ("loop", "batched")}
    assert outs["loop"].actions.shape == (2, 8, 23) and outs["loop"].expert_names == ("left", "right", "rel_traj")
    assert (outs["loop"].actions - outs["batched"].actions).abs().max() <= 1e-4


def test_camera_without_crop_is_resized_and_cameras_do_not_share_encoders() -> None:
    cfg = preset("tiny").replace(vision={"cameras": [{"name": "head", "crop": None, "resize": [64, 64]},
                                                     {"name": "left_wrist", "crop": [76, 76]}], "feature_dim": 8})
    policy = ready(cfg).eval()
    enc = policy.obs_encoder
    assert enc.image_encoders["head"] is not enc.image_encoders["left_wrist"]
    assert enc.image_encoders["head"].backbone.conv1.weight.data_ptr() != enc.image_encoders["left_wrist"].backbone.conv1.weight.data_ptr()
    batch = make_batch(cfg, 1)
    vis = enc.visual_features(obs_of(batch))
    assert vis is not None and vis.shape == (1, cfg.n_obs_steps, 16)
    with pytest.raises(ValueError, match="images/head"):
        policy.predict_action({**obs_of(batch), "images/head": batch["images/head"][..., :2]})


def test_every_expert_sees_the_objects_in_its_own_frame_normalized_like_its_actions() -> None:
    # Independent computation with scipy: the object pose in the frame of each arm slot of the
    # expert (left: left EE frame, base_rel: base rotation re-centred at each hand, rel_traj: each
    # hand's own frame), [p, c¹, c²], p normalized by the normalizer's offset of that arm in that
    # frame and its scale; only the newest observation step counts.
    from scipy.spatial.transform import Rotation

    cfg = preset("tiny").replace(objects=("tray", "cup"))
    policy = ready(cfg)
    enc, norm = policy.obs_encoder, policy.normalizer
    obs = obs_of(make_batch(cfg, 3, seed=4, dtype=torch.float64))
    assert enc.cond_dim == cfg.n_obs_steps * enc.step_dim + 2 * 2 * 9
    ee = {a: obs[f"ee_{a}"][:, -1].numpy() for a in ("left", "right")}
    for expert in cfg.experts:
        got = enc.object_features(obs, expert).numpy().reshape(3, 2, 2, 9)  # (B, arm slot, object, 9)
        s, offset = norm.position_scale[expert], norm.position_offset[expert]
        for b in range(3):
            for a, arm in enumerate(("left", "right")):
                R_e = Rotation.from_matrix(ee[arm][b, :3, :3])
                p_e = ee[arm][b, :3, 3]
                for k, name in enumerate(cfg.objects):
                    P = obs[f"objects/{name}"][b, -1].numpy()
                    R_o, p_o = Rotation.from_matrix(P[:3, :3]), P[:3, 3]
                    if expert == "base_rel":
                        R, p = R_o, p_o - p_e
                    elif expert == "rel_traj":
                        R, p = R_e.inv() * R_o, R_e.inv().apply(p_o - p_e)
                    else:  # left / right: both slots in that hand's frame
                        hand = ee[expert][b]
                        R_h = Rotation.from_matrix(hand[:3, :3])
                        R, p = R_h.inv() * R_o, R_h.inv().apply(p_o - hand[:3, 3])
                    m = R.as_matrix()
                    expected = np.concatenate([(p - offset[a]) / s, m[:, 0], m[:, 1]])
                    np.testing.assert_allclose(got[b, a, k], expected, atol=1e-5)
    # the older observation step of an object does not enter; the newest does
    older = {**obs, "objects/tray": obs["objects/tray"].clone()}
    older["objects/tray"][:, 0] = obs["objects/cup"][:, 0]
    cond = policy.conditioning(obs)[0]
    assert torch.equal(policy.conditioning(older)[0], cond)
    newer = {**obs, "objects/tray": obs["objects/tray"].clone()}
    newer["objects/tray"][:, -1] = obs["objects/cup"][:, -1]
    assert (policy.conditioning(newer)[0] - cond).abs().max() > 1e-2
    assert policy.predict_action(obs).actions.shape == (3, cfg.horizon, 20)


def test_a_policy_with_objects_refuses_an_observation_without_them() -> None:
    cfg = preset("tiny").replace(objects=("tray",))
    assert "objects/tray" in cfg.obs_keys
    assert PolicyConfig.from_json(cfg.to_json()).objects == ("tray",)  # saved with the checkpoint config
    policy = ready(cfg)
    obs = obs_of(make_batch(cfg, 2))
    with pytest.raises(ValueError, match="missing 'objects/tray'"):
        policy.predict_action({k: v for k, v in obs.items() if k != "objects/tray"})
    with pytest.raises(ValueError, match="'objects/tray' must have shape"):
        policy.predict_action({**obs, "objects/tray": obs["objects/tray"][..., :3, :]})
    with pytest.raises(ValueError, match="objects must be distinct"):
        cfg.replace(objects=("tray", "tray"))
    assert "base_pose" in preset("real").obs_keys  # odometry aligns a two-step history
    assert "base_pose" not in preset("real", n_obs_steps=1).obs_keys


def test_inference_runs_in_eval_mode_whatever_the_modules_modes_and_restores_the_roots() -> None:
    """predict_action samples in eval mode and leaves every module in the root's mode of before
    the call — also when only a submodule was left in training mode (the skip for a policy that
    is all in eval mode must not miss it)."""
    cfg = preset("tiny")
    policy = perturb_(ready(cfg), std=0.3, seed=2)
    obs = obs_of(make_batch(cfg, 2))
    seen: list[bool] = []
    policy.router.register_forward_pre_hook(lambda module, args: seen.append(module.training))

    def sample() -> torch.Tensor:
        seen.clear()
        out = policy.predict_action(obs, generator=torch.Generator().manual_seed(5)).actions
        assert seen and not any(seen)  # the router ran in eval mode at every step
        return out

    policy.eval()
    reference = sample()
    assert not any(m.training for m in policy.modules())
    policy.train()
    assert torch.equal(sample(), reference) and all(m.training for m in policy.modules())
    policy.eval()
    policy.router.train()  # a submodule left in training mode under an eval root
    assert torch.equal(sample(), reference) and not any(m.training for m in policy.modules())
