"""Point-cloud branch: permutation invariance, finite-point sampling."""

from __future__ import annotations

import pytest
import torch

from mof_core.models.pointcloud import PointNetEncoder, sample_points

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_pointnet_is_invariant_to_the_order_of_points() -> None:
    torch.manual_seed(0)
    enc = PointNetEncoder(feature_dim=16, hidden=(8, 16))
    pts = torch.randn(3, 50, 3)
    perm = torch.randperm(50)
    assert torch.allclose(enc(pts[:, perm]), enc(pts), atol=1e-6)
    assert (enc(pts + 0.5) - enc(pts)).abs().max() > 1e-3  # but not to moving the cloud
    with pytest.raises(ValueError, match="PointNetEncoder"):
        enc(torch.randn(3, 50, 2))


def test_sampling_keeps_only_finite_points() -> None:
    pts = torch.randn(2, 40, 3)
    pts[0, ::2] = float("nan")  # a pointmap with holes: 20 finite points left in cloud 0
    pts[1, 5] = float("inf")
    for random in (False, True):
        out = sample_points(pts, 16, random=random, generator=torch.Generator().manual_seed(0))
        assert out.shape == (2, 16, 3) and bool(torch.isfinite(out).all())
        # every sampled point is a point of its cloud, and no point is drawn twice
        for i in range(2):
            match = (out[i][:, None, :] == pts[i][None]).all(-1)
            assert bool(match.any(-1).all()) and int(match.any(0).sum()) == 16
    a = sample_points(pts, 16, random=False)
    assert torch.equal(a, sample_points(pts, 16, random=False))  # inference sampling is fixed
    r1 = sample_points(pts, 16, True, torch.Generator().manual_seed(1))
    r2 = sample_points(pts, 16, True, torch.Generator().manual_seed(2))
    assert not torch.equal(r1, r2)
    with pytest.raises(ValueError, match="finite points"):
        sample_points(pts, 25, random=False)
