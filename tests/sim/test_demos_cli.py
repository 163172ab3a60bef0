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


def test_demos_are_executed_by_the_controller_with_the_base_driving(tmp_path, capsys) -> None:
    """Serving: the base drives ~0.35 m to the table under the whole-body controller; what is
    stored is what it executed: each action (odometry frame) is where the tool centre arrives."""
    out = tmp_path / "serve"
    code = main(["demos", "--task", "serving", "--episodes", "1", "--out", str(out), "--seed", "7", "--low-dim", "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["successes"] == summary["stored"] == 1 and summary["refused"] == 0
    (episode,) = summary["per_episode"]
    assert episode["peak_wrist_force_n"] < 60.0 and episode["base_travel_m"] > 0.25
    store = EpisodeStore.open(out)
    ep = store.episode(0)
    assert {"objects/cup", "objects/plate", "objects/table"} <= set(ep)
    base_x = ep["base_pose"][:, 0, 3]
    assert base_x[-1] - base_x[0] > 0.25
    lag = 2  # steps: the controller's 1 Hz low-pass
    for side, arm in (("ee_left", slice(0, 3)), ("ee_right", slice(9, 12))):
        reached = np.einsum("tij,tjk->tik", ep["base_pose"][lag:], ep[side][lag:])[:, :3, 3]
        err = np.linalg.norm(ep["action"][:-lag, arm] - reached, axis=1)
        # in the base frame instead of odometry the error would grow to the 0.3 m+ drive
        assert float(np.median(err)) < 0.03 and float(np.max(err)) < 0.12, side


def test_demos_refuse_episodes_over_the_wrist_force_limit(tmp_path, capsys) -> None:
    out = tmp_path / "strict"
    code = main(["demos", "--task", "lift_tray", "--episodes", "1", "--out", str(out), "--low-dim", "--json",
                 "--max-wrist-force", "1.0"])  # fmt: skip
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    (episode,) = summary["per_episode"]
    assert summary["successes"] == 1 and summary["stored"] == 0 and summary["refused"] == 1
    assert episode["peak_wrist_force_n"] > 1.0 and "peak wrist force" in episode["refused"]
    assert EpisodeStore.open(out).n_episodes == 0
    code = main(["demos", "--task", "lift_tray", "--episodes", "1", "--out", str(tmp_path / "z"), "--low-dim",
                 "--max-wrist-force", "0"])  # fmt: skip
    assert code == 2 and "max-wrist-force" in capsys.readouterr().err


def test_demos_in_worker_processes_store_the_same_episodes_in_seed_order(tmp_path, capsys) -> None:
    """--workers 2 runs the seeds in two processes; the store (order, seeds, every array) is the
    one a single process writes."""
    stores = {}
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        code = main(["demos", "--task", "lift_tray", "--episodes", "3", "--out", str(out), "--seed", "50",
                     "--low-dim", "--json", "--workers", str(workers)])  # fmt: skip
        assert code == 0
        summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert [e["seed"] for e in summary["per_episode"]] == [50, 51, 52]
        stores[workers] = EpisodeStore.open(out)
    one, two = stores[1], stores[2]
    assert two.episode_seeds == one.episode_seeds == [50, 51, 52]
    for i in range(3):
        a, b = one.episode(i), two.episode(i)
        assert set(a) == set(b)
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    code = main(["demos", "--task", "lift_tray", "--episodes", "1", "--out", str(tmp_path / "w0"), "--low-dim",
                 "--workers", "0"])  # fmt: skip
    assert code == 2 and "--workers" in capsys.readouterr().err
