"""The one check that a dict read back from JSON names only fields of the dataclass it builds.

Every typed config's ``from_dict`` (policy, its sub-configs, training, closed-loop experiments)
refuses a key it does not know instead of dropping it: a misspelt ``"num_inference_step"`` in a
saved config would otherwise train or evaluate with the default and say nothing.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from typing import Any


def refuse_unknown_keys(d: Iterable[str], kind: Any, what: str | None = None) -> None:
    """Raise ValueError naming the keys of ``d`` that are no field of the dataclass ``kind``.

    ``what`` names the config in the message (default: the class name), e.g. "unknown
    TrainConfig keys ['lr_typo']; known keys are [...]".
    """
    known = {f.name for f in dataclasses.fields(kind)}
    unknown = set(d) - known
    if unknown:
        raise ValueError(f"unknown {what or kind.__name__} keys {sorted(unknown)}; known keys are {sorted(known)}")
