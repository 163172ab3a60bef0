"""`mof_core.config_keys`: every typed config's from_dict refuses keys it does not know."""

from __future__ import annotations

import dataclasses

import pytest

from mof_core.config_keys import refuse_unknown_keys
from mof_core.experiments.closed_loop import ExperimentSettings
from mof_core.policy.config import PolicyConfig
from mof_core.train.config import TrainConfig


@dataclasses.dataclass
class _Pair:
    alpha: int = 0
    beta: int = 1


def test_known_keys_pass_and_unknown_ones_are_named_sorted() -> None:
    refuse_unknown_keys({}, _Pair)
    refuse_unknown_keys({"alpha": 1, "beta": 2}, _Pair)
    with pytest.raises(ValueError) as err:
        refuse_unknown_keys({"alpha": 1, "zeta": 0, "gamma": 0}, _Pair)
    message = str(err.value)
    assert message.startswith("unknown _Pair keys ['gamma', 'zeta']"), message
    assert "known keys are ['alpha', 'beta']" in message
    with pytest.raises(ValueError, match="unknown pair keys"):
        refuse_unknown_keys(["delta"], _Pair, "pair")


@pytest.mark.parametrize(
    ("build", "good", "typo", "named"),
    [
        (TrainConfig.from_dict, {"lr": 3e-4}, {"lr": 3e-4, "lr_typo": 1.0}, "TrainConfig keys ['lr_typo']"),
        (PolicyConfig.from_dict, {}, {"horizon_": 8}, "PolicyConfig keys ['horizon_']"),
        (PolicyConfig.from_dict, {"scheduler": {"num_inference_steps": 8}},
         {"scheduler": {"num_inference_step": 8}}, "scheduler keys ['num_inference_step']"),
        (PolicyConfig.from_dict, {"vision": {"feature_dim": 32}}, {"vision": {"feature_dims": 32}}, "vision keys ['feature_dims']"),
        (ExperimentSettings.from_dict, {"task": "lift_tray", "variants": ("mof_moe",)},
         {"task": "lift_tray", "variants": ("mof_moe",), "episode": 3}, "ExperimentSettings keys ['episode']"),
    ],
)  # fmt: skip
def test_each_from_dict_refuses_a_misspelt_key(build, good, typo, named) -> None:  # type: ignore[no-untyped-def]
    build(good)  # the same dict without the typo builds
    with pytest.raises(ValueError, match=r"unknown " + named.replace("[", r"\[").replace("]", r"\]")):
        build(typo)
