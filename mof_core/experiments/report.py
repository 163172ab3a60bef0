"""What the experiments' reports share: results files, mean ± standard error over training
seeds, the check that runs being combined used the same settings, and the bar charts.

Standard error over n seeds (the paper's tables: mean ± std. err. over 3 seeds)::

    x̄ = (1/n) Σ x_i,    SE = s / √n,    s² = (1/(n−1)) Σ (x_i − x̄)²        (SE = 0 for n = 1:
                                                                          no spread is measured)
"""

from __future__ import annotations

import json
import math
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import Any

RESULTS_FILE = "results.json"


def load_results(path: str | Path) -> dict[str, Any]:
    """A run's results: its ``results.json``, given the file or the run's directory."""
    path = Path(path)
    return json.loads((path / RESULTS_FILE if path.is_dir() else path).read_text())


def mean_and_sem(values: Sequence[float]) -> tuple[float, float]:
    """(x̄, SE) of the values (see the module docstring); ValueError for no value."""
    n = len(values)
    if n == 0:
        raise ValueError("mean_and_sem needs at least one value")
    mean = math.fsum(values) / n
    if n == 1:
        return mean, 0.0
    var = math.fsum((v - mean) ** 2 for v in values) / (n - 1)
    return mean, math.sqrt(var / n)


def format_mean_sem(mean: float, sem: float | None, digits: int = 4) -> str:
    """``"0.1234 ± 0.0056"`` (the mean alone when there is no standard error)."""
    return f"{mean:.{digits}f}" if sem is None else f"{mean:.{digits}f} ± {sem:.{digits}f}"


def comparable_settings(settings: Mapping[str, Any], ignore: Collection[str]) -> dict[str, Any]:
    """The settings without the keys that may differ between runs that are combined."""
    return {k: v for k, v in settings.items() if k not in ignore}


def require_same_settings(where: str | Path, settings: Mapping[str, Any], reference: Mapping[str, Any],
                          ignore: Collection[str], what: str) -> None:
    """ValueError ``"<where>: settings differ from <what> (key: a != b, …)"`` unless the two
    agree on every key outside ``ignore``."""
    a, b = comparable_settings(settings, ignore), comparable_settings(reference, ignore)
    if a == b:
        return
    keys = sorted(set(a) | set(b), key=str)
    diff = ", ".join(f"{k}: {a.get(k)!r} != {b.get(k)!r}" for k in keys if a.get(k) != b.get(k))
    raise ValueError(f"{where}: settings differ from {what} ({diff})")


def variant_colour(variant: str, highlight: Collection[str] = ()) -> str:
    """Bars by kind: diagnostics (@…) light grey, projection ablations red, MoF blues, the
    highlighted variants (the best single frame) green, other baselines grey."""
    if "@" in variant:
        return "#ccc"
    if "ortho_proj" in variant:
        return "#c44"
    if variant.startswith("mof_moe"):
        return "#37c"
    if variant.startswith("mof_"):
        return "#59e"
    return "#3a7" if variant in highlight else "#888"


def bar_panel(ax: Any, names: Sequence[str], values: Sequence[float], errors: Sequence[float], ylabel: str,
              highlight: Collection[str] = (), log: bool = False) -> None:
    """One panel of bars on a matplotlib Axes: a bar per variant, coloured by `variant_colour`,
    with error bars where any error is non-zero (standard errors over seeds)."""
    ax.bar(range(len(names)), values, yerr=list(errors) if any(errors) else None, capsize=3,
           color=[variant_colour(n, highlight) for n in names])
    if log:
        ax.set_yscale("log")
    ax.set_xticks(range(len(names)))
    ax.set_xticklabels(names, rotation=25, ha="right", fontsize=8)
    ax.set_ylabel(ylabel)


def new_figure(panels: int, width_per_panel: float, height: float = 4.0) -> tuple[Any, list[Any]]:
    """A matplotlib figure (Agg backend: no display needed) with ``panels`` axes side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, panels, figsize=(width_per_panel * panels, height), squeeze=False)
    return fig, list(axes[0])


def save_figure(fig: Any, path: str | Path, title: str) -> None:
    import matplotlib.pyplot as plt

    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
