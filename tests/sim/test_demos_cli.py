"""`mof demos`: writes an episode store the training side can open, prints the JSON summary,
and refuses the held-out evaluation seeds."""

from __future__ import annotations

import json

import numpy as np

from mof_core.cli import main
from mof_core.data.store import EpisodeStore
from sim_bridge.tasks import EVAL_SEEDS


def test_demos_writes_a_store_and_reports_json(tmp_path, capsys) -> None:
    out = tmp_path / "lift"
    code = main(["demos", "--task", "lift_tray", "--episodes", "2", "--out", str(out), "--seed", "40",
                 "--json", "--image-size", "32", "32"])  # fmt: skip
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {"task", "episodes", "successes", "success_rate", "out"} <= set(summary)
    assert summary["task"] == "lift_tray" and summary["episodes"] == 2 and summary["out"] == str(out)
    assert summary["success_rate"] == summary["successes"] / 2 == 1.0
    store = EpisodeStore.open(out)
    assert store.n_episodes == 2 and store.episode_seeds == [40, 41] and store.episode_success == [True, True]
    assert store.attrs["task"] == "lift_tray" and store.action_dt == 0.2
    assert tuple(store.cameras) == ("head", "left_wrist", "right_wrist")
    action = np.asarray(store.array("action"))
    assert action.shape[1] == 20 and np.all(np.isfinite(action))
    head = np.asarray(store.array("images/head")[:5])
    assert head.shape == (5, 32, 32, 3) and head.std() > 5
    # Grippers start open and end closed on the handles (left, right: the last two channels).
    ep = store.episode(0, keys=["action", "gripper"])
    assert np.all(ep["action"][0, 18:] == 0.0) and np.all(ep["action"][-1, 18:] == 1.0)
    assert np.all(ep["gripper"][-1] > 0.6)


def test_demos_refuses_evaluation_seeds_and_existing_output(tmp_path, capsys) -> None:
    code = main(["demos", "--task", "lift_tray", "--episodes", "2", "--out", str(tmp_path / "x"),
                 "--seed", str(EVAL_SEEDS.start - 1), "--low-dim"])  # fmt: skip
    assert code == 2 and "evaluation" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    (tmp_path / "y").mkdir()
    code = main(["demos", "--task", "lift_tray", "--episodes", "1", "--out", str(tmp_path / "y"), "--low-dim"])
    assert code == 2 and "exists" in capsys.readouterr().err
