"""The router-weights plot of a recorded `mof sim` run (the paper's Fig. 4), read back from its MCAP file."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def router_episodes_from_mcap(mcap_path: Path) -> tuple[tuple[str, ...], list[Any]]:
    """The recorded late-phase router weights cut into the recorded episodes (metadata records).

    An episode holds the messages whose log time (wall clock, never rewound) lies in its
    ``log_start_ns..log_end_ns``; sim time restarts at every reset, so stamps of different
    episodes overlap and only order the chunks within one. Returns (expert names, one
    `RouterEpisode` per episode that has chunks); chunks planned between episodes belong to none.
    """
    import numpy as np

    from mof_core.analysis.router_plot import RouterEpisode
    from mof_ros.messages import router_weights_from_msg
    from mof_ros.recorder import read_messages, read_metadata

    stamps, logs, weights = [], [], []
    names: tuple[str, ...] = ()
    for _topic, log_ns, msg in read_messages(mcap_path, ["/mof/router_weights"]):
        data = router_weights_from_msg(msg)
        names = data.expert_names
        stamps.append(data.stamp_ns)
        logs.append(log_ns)
        weights.append(data.weights)
    if not stamps:
        return names, []
    stamps_a, logs_a, weights_a = np.asarray(stamps, dtype=np.int64), np.asarray(logs, dtype=np.int64), np.asarray(weights)
    episodes = []
    for meta in read_metadata(mcap_path, "episode"):
        lo, hi = int(json.loads(meta["log_start_ns"])), int(json.loads(meta["log_end_ns"]))
        sel = (logs_a >= lo) & (logs_a <= hi)
        if sel.any():
            episodes.append(RouterEpisode(stamps_a[sel], weights_a[sel]))
    return names, episodes


def router_plot_from_mcap(mcap_path: Path, png_path: Path, title: str) -> Path | None:
    """The Fig. 4 style PNG of a recorded run; None when it holds no router weights in an episode."""
    from mof_core.analysis.router_plot import plot_router_weights, router_trajectories

    names, episodes = router_episodes_from_mcap(mcap_path)
    if not episodes:
        return None
    plot_router_weights(router_trajectories(episodes, names), png_path, title=title)
    return png_path
