"""Image encoder: ResNet-18 with GroupNorm and a spatial-softmax head (Diffusion Policy's
robomimic encoder), one per camera.

Parameter names follow torchvision's ``resnet18`` (``conv1``, ``bn1``, ``layer1.0.conv1``,
``layer2.0.downsample.0``, …) so a torchvision ImageNet file can be loaded from a local path
(`load_torchvision_weights`); nothing is ever downloaded and torchvision is not needed. As in
Diffusion Policy every BatchNorm is replaced by GroupNorm(C/16 groups, C) — batch statistics are
a poor fit for small, correlated robot batches — so only the convolution weights of an ImageNet
file carry over (the BatchNorm statistics have no GroupNorm counterpart; the GroupNorm affine
parameters start at (1, 0) as in Diffusion Policy's ``replace_bn_with_gn``).

Spatial softmax (Levine et al.): a 1×1 conv maps the C×H×W feature map to K keypoint maps; for
each map a softmax over the H·W positions gives expected image coordinates

    (x̄_k, ȳ_k) = Σ_{ij} softmax(f_k)_{ij} (x_j, y_i),   x, y ∈ [−1, 1],

and the 2K coordinates go through a Linear layer to the feature vector.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

#: ImageNet channel statistics (torchvision's), applied to RGB in [0, 1].
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def group_norm(channels: int) -> nn.GroupNorm:
    """GroupNorm with 16 channels per group (Diffusion Policy's replacement for BatchNorm2d)."""
    return nn.GroupNorm(num_groups=max(1, channels // 16), num_channels=channels)


class BasicBlock(nn.Module):
    """torchvision's ResNet BasicBlock with GroupNorm: y = relu(x' + bn2(conv2(relu(bn1(conv1 x)))))."""

    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = group_norm(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = group_norm(planes)
        self.downsample: nn.Module | None = None
        if stride != 1 or inplanes != planes:
            self.downsample = nn.Sequential(nn.Conv2d(inplanes, planes, 1, stride, bias=False), group_norm(planes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18Trunk(nn.Module):
    """ResNet-18 convolutional trunk (no avgpool / fc): (N, 3, H, W) → (N, 512, ⌈H/32⌉, ⌈W/32⌉)."""

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = group_norm(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = nn.Sequential(BasicBlock(64, 64), BasicBlock(64, 64))
        self.layer2 = nn.Sequential(BasicBlock(64, 128, 2), BasicBlock(128, 128))
        self.layer3 = nn.Sequential(BasicBlock(128, 256, 2), BasicBlock(256, 256))
        self.layer4 = nn.Sequential(BasicBlock(256, 512, 2), BasicBlock(512, 512))
        self.out_channels = 512
        for m in self.modules():
            if isinstance(m, nn.Conv2d):  # torchvision's initialization
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


class SpatialSoftmax(nn.Module):
    """(N, C, H, W) → (N, 2K) expected keypoint coordinates in [−1, 1] (x then y per keypoint)."""

    def __init__(self, in_channels: int, num_keypoints: int = 32, temperature: float = 1.0) -> None:
        super().__init__()
        if num_keypoints < 1 or temperature <= 0:
            raise ValueError(f"SpatialSoftmax needs num_keypoints ≥ 1 and temperature > 0, got {num_keypoints}, {temperature}")
        self.nets = nn.Conv2d(in_channels, num_keypoints, 1)
        self.num_keypoints = num_keypoints
        self.temperature = temperature

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = self.nets(x)
        n, k, h, w = f.shape
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=x.dtype)
        attn = torch.softmax(f.reshape(n, k, h * w) / self.temperature, dim=-1).view(n, k, h, w)
        ex = (attn.sum(dim=2) * xs).sum(dim=-1)
        ey = (attn.sum(dim=3) * ys).sum(dim=-1)
        return torch.stack([ex, ey], dim=-1).reshape(n, 2 * k)


class ResNet18Encoder(nn.Module):
    """One camera's encoder: RGB (N, 3, H, W) in [0, 1] → feature (N, feature_dim).

    ImageNet normalization, the GroupNorm ResNet-18 trunk, spatial softmax, Linear.
    """

    mean: torch.Tensor  # buffers (register_buffer in __init__)
    std: torch.Tensor

    def __init__(self, feature_dim: int = 64, num_keypoints: int = 32) -> None:
        super().__init__()
        self.backbone = ResNet18Trunk()
        self.pool = SpatialSoftmax(self.backbone.out_channels, num_keypoints)
        self.proj = nn.Linear(2 * num_keypoints, feature_dim)
        self.feature_dim = feature_dim
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    @property
    def trunk_dtype(self) -> torch.dtype:
        """The dtype the trunk's weights are stored and run in (fp32, or bf16 for inference)."""
        return self.backbone.conv1.weight.dtype

    def set_trunk_dtype(self, dtype: torch.dtype) -> None:
        """Store and run the convolutional trunk in `dtype` (``torch.bfloat16`` for inference,
        ``torch.float32`` to train). The ImageNet normalization, the spatial softmax and the
        projection stay fp32: the trunk's input is rounded to `dtype` and its feature map cast
        back to fp32 before the softmax, whose expected coordinates bf16 would round to ~3
        digits."""
        if dtype not in (torch.float32, torch.bfloat16):
            raise ValueError(f"trunk dtype must be torch.float32 or torch.bfloat16, got {dtype}")
        self.backbone.to(dtype)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        if rgb.ndim != 4 or rgb.shape[1] != 3:
            raise ValueError(f"ResNet18Encoder expects (N, 3, H, W) images, got {tuple(rgb.shape)}")
        x = (rgb - self.mean) / self.std
        features = self.backbone(x.to(self.trunk_dtype)).to(torch.float32)
        return self.proj(self.pool(features))


def load_torchvision_weights(trunk: ResNet18Trunk, path: str | Path) -> dict[str, list[str]]:
    """Load a local torchvision ``resnet18`` state dict (.pth / .pt via ``torch.load`` with
    ``weights_only=True``, or .safetensors) into `trunk`'s convolutions.

    Returns {"loaded": [...], "skipped": [...]}: the fc layer and the BatchNorm entries are
    skipped (see module docstring). Raises FileNotFoundError for a missing file and ValueError
    when a convolution the trunk needs is absent or has another shape (nothing is changed then).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"ImageNet weights file not found: {path} (weights are never downloaded)")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        sd: Mapping[str, torch.Tensor] = load_file(str(path))
    else:
        sd = torch.load(str(path), map_location="cpu", weights_only=True)
        if not isinstance(sd, Mapping):
            raise ValueError(f"{path} does not hold a state dict")
    own = trunk.state_dict()
    conv_keys = [k for k in own if k.endswith(".weight") and own[k].ndim == 4]
    missing = [k for k in conv_keys if k not in sd]
    if missing:
        raise ValueError(f"{path} is not a torchvision resnet18 state dict: missing {missing[:4]}")
    bad = [k for k in conv_keys if tuple(sd[k].shape) != tuple(own[k].shape)]
    if bad:
        raise ValueError(f"{path}: shape mismatch for {bad[0]}: {tuple(sd[bad[0]].shape)} vs {tuple(own[bad[0]].shape)}")
    with torch.no_grad():
        for k in conv_keys:
            own[k].copy_(sd[k].to(own[k].dtype))
    return {"loaded": conv_keys, "skipped": sorted(k for k in sd if k not in conv_keys)}


def crop_images(images: torch.Tensor, crop: tuple[int, int], random: bool, generator: torch.Generator | None = None) -> torch.Tensor:
    """Crop (N, C, H, W) to `crop`: a random window per image (training) or the centre (eval)."""
    n, _, h, w = images.shape
    ch, cw = crop
    if ch > h or cw > w:
        raise ValueError(f"crop {crop} is larger than the image {(h, w)}")
    if (ch, cw) == (h, w):
        return images
    if not random:
        top, left = (h - ch) // 2, (w - cw) // 2
        return images[:, :, top : top + ch, left : left + cw]
    tops = torch.randint(0, h - ch + 1, (n,), generator=generator, device="cpu")
    lefts = torch.randint(0, w - cw + 1, (n,), generator=generator, device="cpu")
    rows = (tops[:, None] + torch.arange(ch)[None]).to(images.device)  # (N, ch)
    cols = (lefts[:, None] + torch.arange(cw)[None]).to(images.device)  # (N, cw)
    idx_n = torch.arange(n, device=images.device)[:, None, None]
    out = images.permute(0, 2, 3, 1)[idx_n, rows[:, :, None], cols[:, None, :]]  # (N, ch, cw, C)
    return out.permute(0, 3, 1, 2)


def uint8_to_float(images: torch.Tensor) -> torch.Tensor:
    """(…, H, W, 3) uint8 → (…, 3, H, W) float in [0, 1]."""
    if images.dtype != torch.uint8:
        raise ValueError(f"camera images must be uint8 (…, H, W, 3), got dtype {images.dtype}")
    if images.shape[-1] != 3:
        raise ValueError(f"camera images must have 3 channels last, got shape {tuple(images.shape)}")
    return images.movedim(-1, -3).to(torch.float32) / 255.0


def resize_images(images: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize of (N, C, H, W) (antialiased when shrinking)."""
    if tuple(images.shape[-2:]) == tuple(size):
        return images
    return F.interpolate(images, size=size, mode="bilinear", align_corners=False, antialias=True)
