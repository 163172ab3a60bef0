"""Tests of mof_core.action_space.ActionLayout: the 20/30/23-D layouts (the order is a contract),
validation of hand-built layouts, and JSON round trips."""

from __future__ import annotations

import json

import pytest

from mof_core.action_space import ActionLayout, ArmChannels, PointChannels


def _xyz(prefix: str) -> list[str]:
    return [f"{prefix}.{a}" for a in "xyz"]


def _pose(arm: str) -> list[str]:
    return _xyz(f"{arm}.pos") + _xyz(f"{arm}.col1") + _xyz(f"{arm}.col2")


def test_bimanual_20d_order() -> None:
    layout = ActionLayout.bimanual()
    assert layout.dim == 20 and layout.n_arms == 2 and layout.n_transforms == 2 and layout.gripper_dim == 1
    assert list(layout.channel_names) == [*_pose("left"), *_pose("right"), "left.gripper", "right.gripper"]
    left, right = layout.arms
    assert (left.position, left.rot_col1, left.rot_col2, left.gripper) == (slice(0, 3), slice(3, 6), slice(6, 9), slice(18, 19))
    assert (right.position, right.rot_col1, right.rot_col2, right.gripper) == (
        slice(9, 12), slice(12, 15), slice(15, 18), slice(19, 20),
    )
    assert layout.gripper_channels == (18, 19)
    assert layout.position_groups == (slice(0, 3), slice(9, 12))


def test_bimanual_30d_dexterous_order() -> None:
    layout = ActionLayout.bimanual(gripper_dim=6)
    assert layout.dim == 30 and layout.gripper_dim == 6
    fingers = [f"left.finger{i}" for i in range(6)] + [f"right.finger{i}" for i in range(6)]
    assert list(layout.channel_names) == [*_pose("left"), *_pose("right"), *fingers]
    assert layout.arm("right").gripper == slice(24, 30)


def test_real_23d_has_look_at_point_last() -> None:
    layout = ActionLayout.real()
    assert layout.dim == 23 and layout.n_transforms == 3
    assert layout.channel_names[:20] == ActionLayout.bimanual().channel_names
    assert list(layout.channel_names[20:]) == _xyz("look_at")
    assert layout.points == (PointChannels("look_at", slice(20, 23)),)
    assert layout.point_slices == {"look_at": slice(20, 23)} and ActionLayout.bimanual().point_slices == {}
    kinds = [(s, k, i) for s, k, i in layout.vector_groups]
    assert kinds[-1] == (slice(20, 23), "point", 2)
    assert [k for _, k, _ in kinds].count("rotation") == 4


@pytest.mark.parametrize("layout", [ActionLayout.bimanual(), ActionLayout.bimanual(6), ActionLayout.real()])
def test_json_round_trip(layout: ActionLayout) -> None:
    text = layout.to_json()
    assert ActionLayout.from_json(text) == layout
    assert json.loads(text)["channel_names"] == list(layout.channel_names)
    assert ActionLayout.from_channel_names(layout.channel_names) == layout


def test_layouts_are_hashable_value_objects() -> None:
    assert hash(ActionLayout.bimanual()) == hash(ActionLayout.from_json(ActionLayout.bimanual().to_json()))
    table = {ActionLayout.bimanual(): "20", ActionLayout.bimanual(6): "30", ActionLayout.real(): "23"}
    assert table[ActionLayout.from_channel_names(ActionLayout.real().channel_names)] == "23"
    assert ActionLayout.bimanual() != ActionLayout.real()


def test_channels_must_tile_without_overlap_or_gap() -> None:
    arm = ArmChannels("left", slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 10))
    ActionLayout(arms=(arm,))
    with pytest.raises(ValueError, match="without gaps or overlap"):
        ActionLayout(arms=(ArmChannels("left", slice(0, 3), slice(2, 5), slice(6, 9), slice(9, 10)),))
    with pytest.raises(ValueError, match="must be 3 channels wide"):
        ActionLayout(arms=(ArmChannels("left", slice(0, 4), slice(4, 7), slice(7, 10), slice(10, 11)),))
    with pytest.raises(ValueError, match="without gaps"):
        ActionLayout(arms=(ArmChannels("left", slice(0, 3), slice(3, 6), slice(7, 10), slice(10, 11)),))
    with pytest.raises(ValueError, match="dim=12"):
        ActionLayout(arms=(arm,), dim=12)
    with pytest.raises(ValueError, match="unique"):
        ActionLayout(arms=(arm, arm))
    with pytest.raises(ValueError, match="at least one arm"):
        ActionLayout(arms=())
    with pytest.raises(ValueError, match="point p must be 3"):
        ActionLayout(arms=(arm,), points=(PointChannels("p", slice(10, 12)),))


def test_bad_serialized_layouts_raise() -> None:
    d = ActionLayout.bimanual().to_dict()
    d["channel_names"][0] = "left.pos.q"
    with pytest.raises(ValueError, match="channel_names"):
        ActionLayout.from_dict(d)
    with pytest.raises(ValueError, match="not an ActionLayout"):
        ActionLayout.from_dict({"dim": 3})
    with pytest.raises(ValueError, match="match no known"):
        ActionLayout.from_channel_names(["a", "b"])
    with pytest.raises(ValueError, match="gripper_dim"):
        ActionLayout.bimanual(gripper_dim=-1)
    with pytest.raises(KeyError, match="no arm named"):
        ActionLayout.bimanual().arm("middle")
