"""ResNet-18 GN encoder: torchvision names, local ImageNet loading, spatial softmax, crops."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mof_core.models.vision import (
    ResNet18Encoder,
    ResNet18Trunk,
    SpatialSoftmax,
    crop_images,
    load_torchvision_weights,
    uint8_to_float,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def torchvision_style_state_dict(trunk: ResNet18Trunk) -> dict[str, torch.Tensor]:
    """What torchvision's resnet18().state_dict() holds: conv weights, BatchNorm (weight, bias,
    running stats, num_batches_tracked) at the same names as our GroupNorms, and fc."""
    g = torch.Generator().manual_seed(3)
    sd: dict[str, torch.Tensor] = {}
    for k, v in trunk.state_dict().items():
        sd[k] = torch.randn(v.shape, generator=g)
        if v.ndim == 1 and k.endswith(".weight"):
            base = k[: -len(".weight")]
            sd[base + ".running_mean"] = torch.zeros_like(v)
            sd[base + ".running_var"] = torch.ones_like(v)
            sd[base + ".num_batches_tracked"] = torch.tensor(0)
    sd["fc.weight"] = torch.randn(1000, 512, generator=g)
    sd["fc.bias"] = torch.randn(1000, generator=g)
    return sd


def test_torchvision_parameter_names_and_count() -> None:
    trunk = ResNet18Trunk()
    sd = trunk.state_dict()
    conv = [k for k, v in sd.items() if v.ndim == 4]
    assert len(conv) == 20  # 1 stem + 16 block convs + 3 downsample convs
    for k in ("conv1.weight", "bn1.weight", "layer1.0.conv1.weight", "layer1.1.bn2.bias",
              "layer2.0.downsample.0.weight", "layer2.0.downsample.1.weight", "layer4.1.conv2.weight"):
        assert k in sd, k
    # torchvision resnet18: 11,689,512 parameters = convs + 9,600 BN affine + fc 513,000
    assert sum(sd[k].numel() for k in conv) == 11_689_512 - 513_000 - 9_600
    assert sum(p.numel() for p in trunk.parameters()) == 11_689_512 - 513_000


@pytest.mark.parametrize("suffix", [".pth", ".safetensors"])
def test_load_local_imagenet_file(tmp_path: Path, suffix: str) -> None:
    trunk = ResNet18Trunk()
    sd = torchvision_style_state_dict(trunk)
    path = tmp_path / f"resnet18{suffix}"
    if suffix == ".pth":
        torch.save(sd, path)
    else:
        from safetensors.torch import save_file

        save_file(sd, str(path))
    gn_before = trunk.bn1.weight.detach().clone()
    report = load_torchvision_weights(trunk, path)
    assert torch.equal(trunk.conv1.weight, sd["conv1.weight"])
    assert torch.equal(trunk.layer3[0].downsample[0].weight, sd["layer3.0.downsample.0.weight"])  # type: ignore[index]
    assert torch.equal(trunk.bn1.weight, gn_before)  # BatchNorm values do not become GroupNorm values
    assert len(report["loaded"]) == 20 and "fc.weight" in report["skipped"] and "bn1.running_mean" in report["skipped"]


def test_bad_weight_files_change_nothing(tmp_path: Path) -> None:
    trunk = ResNet18Trunk()
    before = {k: v.clone() for k, v in trunk.state_dict().items()}
    with pytest.raises(FileNotFoundError, match="never downloaded"):
        load_torchvision_weights(trunk, tmp_path / "absent.pth")
    sd = torchvision_style_state_dict(trunk)
    del sd["layer4.1.conv2.weight"]
    torch.save(sd, tmp_path / "partial.pth")
    with pytest.raises(ValueError, match=r"layer4\.1\.conv2"):
        load_torchvision_weights(trunk, tmp_path / "partial.pth")
    sd = torchvision_style_state_dict(trunk)
    sd["conv1.weight"] = torch.randn(64, 3, 3, 3)
    torch.save(sd, tmp_path / "wrong.pth")
    with pytest.raises(ValueError, match="shape mismatch"):
        load_torchvision_weights(trunk, tmp_path / "wrong.pth")
    assert all(torch.equal(v, before[k]) for k, v in trunk.state_dict().items())


def test_spatial_softmax_finds_a_peak() -> None:
    ss = SpatialSoftmax(1, num_keypoints=1)
    with torch.no_grad():
        ss.nets.weight.fill_(1.0)
        ss.nets.bias.zero_()
    fmap = torch.zeros(1, 1, 5, 9)
    fmap[0, 0, 1, 6] = 50.0  # row 1 of 5 → y = -0.5, column 6 of 9 → x = 0.5
    out = ss(fmap)
    assert torch.allclose(out, torch.tensor([[0.5, -0.5]]), atol=1e-4)


def test_encoder_output_and_crops() -> None:
    torch.manual_seed(0)
    enc = ResNet18Encoder(feature_dim=64)
    imgs = torch.randint(0, 256, (2, 84, 84, 3), dtype=torch.uint8)
    x = uint8_to_float(imgs)
    assert x.shape == (2, 3, 84, 84) and float(x.max()) <= 1.0
    centre = crop_images(x, (76, 76), random=False)
    assert torch.equal(centre, x[:, :, 4:80, 4:80])
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    r1, r2 = crop_images(x, (76, 76), True, g1), crop_images(x, (76, 76), True, g2)
    assert torch.equal(r1, r2) and r1.shape == (2, 3, 76, 76)
    # each random crop is a window of its own image
    found = [any(torch.equal(r1[i], x[i, :, t : t + 76, s : s + 76]) for t in range(9) for s in range(9)) for i in range(2)]
    assert all(found)
    assert enc(centre).shape == (2, 64)
    with pytest.raises(ValueError, match="larger"):
        crop_images(x, (90, 76), random=False)
    with pytest.raises(ValueError, match="uint8"):
        uint8_to_float(x.permute(0, 2, 3, 1))
