"""mof_ros.sim_cli pieces that need no running nodes: checkpoint lookup, command lines, and the
router plot cut into episodes from a recorded MCAP file."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mof_ros import messages as m
from mof_ros import sim_cli
from mof_ros.recorder import DEFAULT_TOPICS, McapRecorder

pytestmark = pytest.mark.ros
S = 1_000_000_000


def test_checkpoint_lookup_names_every_option(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(sim_cli, "MAIN_JOB_DIR", tmp_path / "runs")
    monkeypatch.setattr(sim_cli, "SHIPPED_DIR", tmp_path / "ship")
    with pytest.raises(FileNotFoundError, match=r"--checkpoint.*main-job.*ship"):
        sim_cli.resolve_checkpoint("lift_tray", None)
    with pytest.raises(FileNotFoundError, match="nope"):
        sim_cli.resolve_checkpoint("lift_tray", str(tmp_path / "nope"))
    (tmp_path / "ship" / "lift_tray").mkdir(parents=True)
    assert sim_cli.resolve_checkpoint("lift_tray", None) == tmp_path / "ship" / "lift_tray"
    (tmp_path / "runs" / "lift_tray" / "checkpoint").mkdir(parents=True)  # the main job's wins
    assert sim_cli.resolve_checkpoint("lift_tray", None) == tmp_path / "runs" / "lift_tray" / "checkpoint"


def test_child_commands_run_on_sim_time(tmp_path) -> None:
    cfg = sim_cli.SimRunConfig(task="lift_tray", checkpoint=tmp_path, episodes=1, out_dir=tmp_path)
    cmds = sim_cli.child_commands(cfg)
    assert set(cmds) == set(sim_cli.NODE_NAMES)
    for name in ("controller_node", "policy_node"):
        assert "use_sim_time:=true" in cmds[name]
    assert f"checkpoint:={tmp_path}" in cmds["policy_node"]
    assert "task:=lift_tray" in cmds["sim_bridge_node"]
    with pytest.raises(ValueError, match="episodes"):
        sim_cli.SimRunConfig(task="t", checkpoint=tmp_path, episodes=0, out_dir=tmp_path)


def test_router_plot_is_cut_into_the_recorded_episodes(tmp_path) -> None:
    from rclpy.serialization import serialize_message

    from mof_ros.recorder import read_metadata

    names = ["base_rel", "left", "right", "rel_traj"]
    path = tmp_path / "run.mcap"
    wall0 = 1_800_000_000 * S  # log times: the wall clock, which never goes back
    with McapRecorder(path, DEFAULT_TOPICS) as rec:
        # sim time restarts near 0 at each reset, so the two episodes' stamps overlap
        for episode, (t0, t1, w0) in enumerate(((1.0, 9.0, 100.0), (0.5, 11.0, 200.0))):
            for k, t in enumerate(np.arange(t0, t1, 1.6)):
                w = np.array([0.7, 0.1, 0.1, 0.1]) if episode == 0 else np.roll([0.7, 0.1, 0.1, 0.1], k % 4)
                msg = m.router_weights_to_msg(np.tile(w, (16, 1)), names, "router", round(t * S))
                rec.write("/mof/router_weights", serialize_message(msg), round(wall0 + (w0 + t) * S), round(t * S))
            rec.add_metadata("episode", {"index": json.dumps(episode),
                                         "log_start_ns": json.dumps(round(wall0 + (w0 + t0) * S)),
                                         "log_end_ns": json.dumps(round(wall0 + (w0 + t1) * S))})
        # a chunk between the episodes (during a reset) belongs to neither
        msg = m.router_weights_to_msg(np.tile([0.25] * 4, (16, 1)), names, "router", 5 * S)
        rec.write("/mof/router_weights", serialize_message(msg), round(wall0 + 150 * S), 5 * S)
    assert len(read_metadata(path, "episode")) == 2
    got_names, episodes = sim_cli.router_episodes_from_mcap(path)
    assert got_names == tuple(names) and len(episodes) == 2
    assert [len(e.stamps_ns) for e in episodes] == [5, 7]
    np.testing.assert_allclose(episodes[0].weights, np.tile([0.7, 0.1, 0.1, 0.1], (5, 1)), atol=1e-6)
    np.testing.assert_allclose(episodes[1].weights[1], [0.1, 0.7, 0.1, 0.1], atol=1e-6)
    png = sim_cli.router_plot_from_mcap(path, tmp_path / "router.png", "test")
    assert png is not None and png.stat().st_size > 1000
    with open(png, "rb") as f:
        assert f.read(4) == b"\x89PNG"
    # an MCAP without router weights gives no plot, not an error
    with McapRecorder(tmp_path / "empty.mcap", DEFAULT_TOPICS):
        pass
    assert sim_cli.router_plot_from_mcap(tmp_path / "empty.mcap", tmp_path / "none.png", "x") is None


def test_seed_is_read_from_the_reset_answer() -> None:
    assert sim_cli._seed_from("reset to seed 1000003") == 1000003
    assert sim_cli._seed_from("seed=7, task lift_tray") == 7
    assert sim_cli._seed_from("ok") is None
