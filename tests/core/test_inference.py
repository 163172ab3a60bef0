"""The inference path: one copy of the weights, bf16, the static sampler (CUDA graph), the loader.

Outputs are compared, nothing is timed (speed is `mof bench policy`)."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import pytest
import torch

from mof_core.bench.policy import _perturb_, synthetic_normalizer, synthetic_observation
from mof_core.policy import DiTConfig, build_policy, preset
from mof_core.policy.inference import load_policy_for_inference, parse_dtype, weights_bytes
from mof_core.policy.mof import MoFPolicy
from mof_core.policy.static_sampling import GraphSampler
from mof_core.train.checkpoint import TrainState, load_policy, save_checkpoint
from mof_core.train.config import RunConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")

#: bf16 weights against fp32 on the same initial noise: the largest action difference relative to
#: the largest action magnitude (measured 0.7 % on tiny, see docs/policy.md for paper / small)
BF16_ACTION_TOLERANCE = 0.03


def policy_of(name: str = "tiny", variant: str | None = None, seed: int = 0) -> MoFPolicy:
    torch.manual_seed(seed)
    config = preset(name, variant) if variant else preset(name)
    policy = build_policy(config).eval()
    _perturb_(policy, seed)  # router head and adaLN-Zero off zero: every path is exercised
    policy.set_normalizer(synthetic_normalizer(config))
    return policy


def gen(seed: int = 3) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def stacked_storages(policy: MoFPolicy) -> set[int]:
    return {t.untyped_storage().data_ptr() for t in policy.stacked_experts()._stacked}


def test_inference_keeps_one_copy_of_the_expert_weights() -> None:
    policy = policy_of()
    obs = synthetic_observation(policy.config, 1, 0)
    before = weights_bytes(policy)
    policy.predict_action(obs, gen())
    # every expert parameter now lives in one of the stacked tensors, and nothing else was added
    storages = stacked_storages(policy)
    assert all(p.untyped_storage().data_ptr() in storages for p in policy.denoisers.parameters())
    assert weights_bytes(policy) == before
    expert_bytes = sum(p.numel() * p.element_size() for p in policy.denoisers.parameters())
    assert policy.stacked_experts().stacked_bytes() == expert_bytes
    # a rebuild of the executor's cache finds the views in place and copies nothing
    ptrs = [t.data_ptr() for t in policy.stacked_experts()._stacked]
    policy.stacked_experts()._weights = None
    policy.predict_action(obs, gen())
    assert [t.data_ptr() for t in policy.stacked_experts()._stacked] == ptrs


def test_aliased_weights_follow_training_and_state_dict() -> None:
    policy = policy_of()
    obs = synthetic_observation(policy.config, 1, 0)
    a = policy.predict_action(obs, gen())
    # an optimizer step on the (aliased) parameters changes what the stacked path computes
    opt = torch.optim.SGD(policy.parameters(), lr=0.1)
    for p in policy.denoisers.parameters():
        p.grad = torch.ones_like(p) * 0.01
    opt.step()
    b = policy.predict_action(obs, gen())
    assert (a.actions - b.actions).abs().max() > 1e-3
    assert (b.actions - policy.predict_action(obs, gen(), execution="loop").actions).abs().max() <= 1e-4
    # a state_dict round trip into a fresh policy reproduces the chunk
    other = policy_of(seed=1)
    other.load_state_dict(policy.state_dict())
    assert torch.equal(other.predict_action(obs, gen()).actions, b.actions)
    # a replaced storage (what .to() does) is noticed: the executor stacks again
    p0 = next(policy.denoisers[0].parameters())
    p0.data = p0.data.clone()
    assert (policy.predict_action(obs, gen()).actions - b.actions).abs().max() == 0
    assert p0.untyped_storage().data_ptr() in stacked_storages(policy)


@pytest.mark.parametrize("name", ["tiny", "tiny_dit", "tiny_camera"])
def test_bf16_actions_within_tolerance_of_fp32(name: str) -> None:
    if name == "tiny_camera":
        from mof_core.policy.config import CameraConfig, VisionConfig

        config = preset("tiny", vision=VisionConfig(cameras=(CameraConfig("head", crop=(76, 76)),), feature_dim=16,
                                                    num_keypoints=8))
        torch.manual_seed(0)
        policy = build_policy(config).eval()
        _perturb_(policy, 0)
        policy.set_normalizer(synthetic_normalizer(config))
    elif name == "tiny_dit":
        config = preset("tiny", denoiser="dit", dit=DiTConfig(d_model=32, n_layers=2, n_heads=4, step_embed_dim=16))
        torch.manual_seed(0)
        policy = build_policy(config).eval()
        _perturb_(policy, 0)
        policy.set_normalizer(synthetic_normalizer(config))
    else:
        policy = policy_of(name)
    obs = synthetic_observation(policy.config, 2, 0)
    ref = policy.predict_action(obs, gen())
    bf = copy.deepcopy(policy)
    bf.set_inference_dtype(torch.bfloat16, trunk_dtype=torch.bfloat16)
    assert bf.expert_dtype == torch.bfloat16
    # the cameras' trunks are bf16; the softmax heads, projections and the router stay fp32
    for param_name, p in bf.obs_encoder.named_parameters():
        assert p.dtype == (torch.bfloat16 if ".backbone." in param_name else torch.float32), param_name
    assert any(".backbone." in n for n, _ in bf.obs_encoder.named_parameters()) == (name == "tiny_camera")
    assert all(p.dtype == torch.float32 for p in bf.router.parameters())
    for execution in ("batched", "loop"):
        out = bf.predict_action(obs, gen(), execution=execution)
        assert out.actions.dtype == torch.float32
        rel = float((out.actions - ref.actions).abs().max() / ref.actions.abs().max())
        assert 0 < rel <= BF16_ACTION_TOLERANCE, (execution, rel)  # > 0: bf16 really ran
    # back to fp32: the weights were rounded to bf16, the computation is fp32 again
    bf.set_inference_dtype(torch.float32)
    assert bf.expert_dtype == torch.float32
    assert all(p.dtype == torch.float32 for p in bf.obs_encoder.parameters())


@pytest.mark.parametrize("native", [True, False])
def test_bf16_trunks_follow_the_cpus_bf16_arithmetic(native: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """``trunk_dtype=None``: bf16 trunks where the CPU computes bf16 itself, fp32 trunks where
    oneDNN would emulate it (slower than fp32 there); the experts are bf16 either way, an explicit
    trunk dtype wins, and fp32 inference keeps fp32 trunks."""
    from mof_core.models import skinny_gemm
    from mof_core.policy.config import CameraConfig, VisionConfig

    monkeypatch.setattr(skinny_gemm, "native_bf16", lambda cpuinfo=None: native)
    config = preset("tiny", vision=VisionConfig(cameras=(CameraConfig("head", crop=(76, 76)),), feature_dim=16,
                                                num_keypoints=8))
    policy = build_policy(config).eval()

    def trunk() -> torch.dtype:
        return next(p.dtype for n, p in policy.obs_encoder.named_parameters() if ".backbone." in n)

    policy.set_inference_dtype(torch.bfloat16)
    assert policy.expert_dtype == torch.bfloat16 and trunk() == (torch.bfloat16 if native else torch.float32)
    policy.set_inference_dtype(torch.bfloat16, trunk_dtype=torch.bfloat16)
    assert trunk() == torch.bfloat16
    policy.set_inference_dtype(torch.float32)
    assert policy.expert_dtype == torch.float32 and trunk() == torch.float32


def test_a_bf16_trunk_keeps_its_softmax_in_fp32_and_its_features_close() -> None:
    """`ResNet18Encoder.set_trunk_dtype(bf16)`: the trunk runs in bf16 (its feature map differs
    from fp32's by bf16 rounding, not more), the spatial softmax and the projection get an fp32
    map (fp32 output), and fp32 → bf16 → fp32 gives the fp32 features of the rounded weights."""
    from mof_core.models.vision import ResNet18Encoder

    torch.manual_seed(0)
    enc = ResNet18Encoder(feature_dim=16, num_keypoints=8).eval()
    rgb = torch.rand(2, 3, 64, 64, generator=gen())
    with torch.no_grad():
        ref = enc(rgb)
        bf = copy.deepcopy(enc)
        bf.set_trunk_dtype(torch.bfloat16)
        assert bf.trunk_dtype == torch.bfloat16 and bf.proj.weight.dtype == torch.float32
        seen: list[torch.Tensor] = []
        bf.pool.register_forward_pre_hook(lambda _m, args: seen.append(args[0]))
        out = bf(rgb)
        assert seen[0].dtype == torch.float32 and out.dtype == torch.float32
        rel = float((out - ref).abs().max() / ref.abs().max())
        assert 0 < rel <= 0.05, rel
        bf.set_trunk_dtype(torch.float32)
        rounded = copy.deepcopy(enc)
        for p in rounded.backbone.parameters():
            p.copy_(p.to(torch.bfloat16).to(torch.float32))
        assert torch.equal(bf(rgb), rounded(rgb))
    with pytest.raises(ValueError, match="trunk dtype"):
        enc.set_trunk_dtype(torch.float16)


def test_bf16_keeps_the_frame_maps_exact() -> None:
    """The frame change happens in fp32 in the bf16 path: the experts' inputs of the first step
    (ᵐ𝒯_c of the same initial noise) and the canonical maps of the same predictions are bitwise
    those of the fp32 path, and the plan is fp32."""
    policy = policy_of()
    bf = copy.deepcopy(policy)
    bf.set_inference_dtype(torch.bfloat16)
    obs = synthetic_observation(policy.config, 1, 0)
    seen: dict[str, list[Any]] = {"fp32": [], "bf16": []}
    for key, p in (("fp32", policy), ("bf16", bf)):
        original = p._expert_inputs

        def record(x: torch.Tensor, plan: Any, original: Any = original, key: str = key) -> torch.Tensor:
            out = original(x, plan)
            seen[key].append((x.clone(), out.clone(), plan))
            return out

        p._expert_inputs = record  # type: ignore[method-assign]
        p.predict_action(obs, gen())
    (x32, in32, plan32), (x16, in16, plan16) = seen["fp32"][0], seen["bf16"][0]
    assert x32.dtype == x16.dtype == in16.dtype == torch.float32
    assert torch.equal(x32, x16) and torch.equal(in32, in16)
    eps = torch.randn(in32.shape, generator=gen(5))
    assert torch.equal(plan32.noises_to_canonical(eps), plan16.noises_to_canonical(eps))
    assert all(t.dtype == torch.float32 for pair in (plan16.state_to_experts, plan16.noise_to_canonical)
               for t in pair if isinstance(t, torch.Tensor))
    # later steps differ (the experts ran in bf16), so the states are not trivially equal
    assert not torch.equal(seen["fp32"][-1][0], seen["bf16"][-1][0])


@pytest.mark.parametrize("variant", [None, "dp_base_rel", "mof_ensemble", "moe_dp", "ortho_proj"])
@pytest.mark.parametrize("dtype", ["fp32", "bf16"])
def test_static_sampler_equals_predict_action(variant: str | None, dtype: str) -> None:
    # the function a CUDA graph captures, run eagerly on the CPU: the same chunk bitwise
    policy = policy_of("tiny", variant)
    policy.set_inference_dtype(parse_dtype(dtype))
    obs = synthetic_observation(policy.config, 2, 1)
    ref = policy.predict_action(obs, gen(), execution="batched")
    out = GraphSampler(policy)(obs, gen())
    assert torch.equal(out.actions, ref.actions)
    assert torch.equal(out.router_weights, ref.router_weights)
    assert out.expert_names == ref.expert_names


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("dtype", ["fp32", "bf16"])
@pytest.mark.parametrize("compile", [False, True])
def test_cuda_graph_sampler_equals_eager(dtype: str, compile: bool) -> None:
    policy = policy_of("small")
    policy.to("cuda")
    policy.set_inference_dtype(parse_dtype(dtype), "cuda")
    sampler = GraphSampler(policy, compile=compile)
    for seed in (0, 1):  # the second call replays the captured graph on new inputs
        obs = {k: v.cuda() for k, v in synthetic_observation(policy.config, 1, seed).items()}
        ref = policy.predict_action(obs, gen(seed), execution="batched")
        out = sampler(obs, gen(seed))
        assert (out.actions - ref.actions).abs().max() <= 1e-3 * max(1.0, float(ref.actions.abs().max()))
    assert sampler._graph is not None


def test_inference_loader_matches_the_checkpoint(tmp_path: Path) -> None:
    policy = policy_of()
    obs = synthetic_observation(policy.config, 1, 0)
    assert policy.normalizer is not None
    ckpt = save_checkpoint(tmp_path / "ckpt", policy, RunConfig(policy=policy.config.to_dict()), policy.normalizer, None, TrainState())
    ref = load_policy(ckpt)
    want = ref.predict_action(obs, gen())
    fp32 = load_policy_for_inference(ckpt, dtype="fp32")
    assert {k: v for k, v in fp32.state_dict().items()}.keys() == ref.state_dict().keys()
    assert all(torch.equal(a, b) for a, b in zip(fp32.state_dict().values(), ref.state_dict().values()))
    assert all(p.untyped_storage().data_ptr() in stacked_storages(fp32) for p in fp32.denoisers.parameters())
    assert torch.equal(fp32.predict_action(obs, gen()).actions, want.actions)
    bf = load_policy_for_inference(ckpt, dtype="bf16")
    assert bf.expert_dtype == torch.bfloat16
    assert all(torch.equal(a.to(b.dtype), b) for a, b in zip(ref.state_dict().values(), bf.state_dict().values()))
    assert bf.stacked_experts().stacked_bytes() * 2 == fp32.stacked_experts().stacked_bytes()
    out = bf.predict_action(obs, gen())
    assert float((out.actions - want.actions).abs().max() / want.actions.abs().max()) <= BF16_ACTION_TOLERANCE
    with pytest.raises(ValueError, match="inference dtype"):
        load_policy_for_inference(ckpt, dtype="fp16")
    (ckpt / "model.safetensors").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="corrupt"):
        load_policy_for_inference(ckpt)


def test_policy_benchmark_reports_dtypes_and_memory(capsys: pytest.CaptureFixture[str]) -> None:
    from mof_core.cli import main

    assert main(["bench", "policy", "--config", "tiny", "--repeats", "1", "--warmup", "0", "--threads", "1",
                 "--dtype", "fp32", "--dtype", "bf16", "--json"]) == 0
    tiny = json.loads(capsys.readouterr().out)["configs"]["tiny"]
    for path in ("naive_loop", "batched", "batched_bf16", "dp_single", "dp_single_bf16", "dp_single_batched_bf16"):
        assert tiny[path]["median_ms"] > 0
    assert set(tiny["ratios"]) >= {"batched_over_naive", "batched_bf16_over_naive", "batched_bf16_over_dp_single_bf16",
                                   "batched_bf16_over_dp_single_batched_bf16"}
    assert tiny["max_abs_diff_actions"] <= 1e-4
    assert 0 < tiny["diff_to_fp32_naive"]["batched_bf16"]["actions"]["max_rel"] <= BF16_ACTION_TOLERANCE
    mem = tiny["memory"]
    assert mem["bf16"]["expert_weights_bytes"] * 2 == mem["fp32"]["expert_weights_bytes"]
    for m in mem.values():
        assert m["peak_rss_bytes"] >= m["rss_after_load_bytes"] >= m["rss_before_load_bytes"] > 0


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal without CUDA")
def test_policy_benchmark_refuses_cuda_without_a_device(capsys: pytest.CaptureFixture[str]) -> None:
    from mof_core.cli import main

    assert main(["bench", "policy", "--config", "tiny", "--device", "cuda"]) == 2
    assert "no CUDA device" in capsys.readouterr().err
