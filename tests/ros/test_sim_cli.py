"""`mof sim` and its pieces: checkpoint lookup, the stack's node commands, the ROS domain it picks,
the router plot cut into episodes from a recorded MCAP file, and, with the three real node
processes and the scripted policy, a clean run (the exported ROS_DOMAIN_ID honoured, guard
latches and the peak wrist force as the recording shows them, no node restarted after a reset,
no shutdown noise) and a SIGKILLed `mof sim` that leaves no node behind."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mof_ros import episodes, sim_config, stack
from mof_ros import messages as m
from mof_ros.processes import process_alive
from mof_ros.recorder import DEFAULT_TOPICS, McapRecorder
from mof_ros.recording_plot import router_episodes_from_mcap, router_plot_from_mcap
from mof_ros.sim_cli import PRIVATE_DOMAINS
from mof_ros.sim_cli import run_domain as run_domain_in
from tests.ros.rosutil import REPO_ROOT, wait_for_nodes

pytestmark = pytest.mark.ros
S = 1_000_000_000
NOISE = "never retrieved"


def test_checkpoint_lookup_names_every_option(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(sim_config, "MAIN_JOB_DIR", tmp_path / "runs")
    monkeypatch.setattr(sim_config, "SHIPPED_DIR", tmp_path / "ship")
    with pytest.raises(FileNotFoundError, match=r"--checkpoint.*main-job.*ship.*scripted"):
        sim_config.resolve_checkpoint("lift_tray", None)
    with pytest.raises(FileNotFoundError, match="nope"):
        sim_config.resolve_checkpoint("lift_tray", str(tmp_path / "nope"))
    (tmp_path / "ship" / "lift_tray").mkdir(parents=True)
    assert sim_config.resolve_checkpoint("lift_tray", None) == tmp_path / "ship" / "lift_tray"
    (tmp_path / "runs" / "lift_tray" / "checkpoint").mkdir(parents=True)  # the main job's wins
    assert sim_config.resolve_checkpoint("lift_tray", None) == tmp_path / "runs" / "lift_tray" / "checkpoint"


def _params_files(cmd: list[str]) -> list[str]:
    return [Path(cmd[i + 1]).name for i, a in enumerate(cmd) if a == "--params-file"]


def test_node_commands_come_from_the_stack_and_run_on_sim_time(tmp_path) -> None:
    cfg = sim_config.SimRunConfig(task="serving", checkpoint=tmp_path, episodes=1, out_dir=tmp_path)
    cmds = sim_config.node_commands(cfg)
    assert tuple(cmds) == stack.NODE_NAMES == ("sim_bridge_node", "controller_node", "policy_node")
    for name in ("controller_node", "policy_node"):
        assert "use_sim_time:=true" in cmds[name]
    assert "use_sim_time:=true" not in cmds["sim_bridge_node"]  # it is the clock
    assert _params_files(cmds["sim_bridge_node"]) == ["sim_bridge.yaml"]
    assert _params_files(cmds["controller_node"]) == ["controller.yaml", "controller_sim.yaml"]  # sim overrides last
    assert _params_files(cmds["policy_node"]) == ["policy.yaml"]
    assert f"checkpoint:={tmp_path}" in cmds["policy_node"] and "policy:=scripted" not in cmds["policy_node"]
    assert "task:=serving" in cmds["sim_bridge_node"] and "low_dim:=true" in cmds["sim_bridge_node"]
    # the scripted policy: no checkpoint, the task's demonstrator
    scripted = sim_config.node_commands(sim_config.SimRunConfig(task="pouring", checkpoint=None, episodes=1,
                                                                out_dir=tmp_path, policy="scripted"))
    policy = " ".join(scripted["policy_node"])
    assert "policy:=scripted" in policy and "task:=pouring" in policy and "checkpoint:=" not in policy
    # cameras of a checkpoint: the sim renders exactly those
    cams = sim_config.node_commands(sim_config.SimRunConfig(task="lift_tray", checkpoint=tmp_path, episodes=1,
                                                            out_dir=tmp_path, cameras=("head",)))
    assert "low_dim:=false" in cams["sim_bridge_node"] and "cameras:=['head']" in cams["sim_bridge_node"]
    with pytest.raises(ValueError, match="episodes"):
        sim_config.SimRunConfig(task="t", checkpoint=tmp_path, episodes=0, out_dir=tmp_path)
    with pytest.raises(ValueError, match="needs a checkpoint"):
        sim_config.SimRunConfig(task="t", checkpoint=None, episodes=1, out_dir=tmp_path)


def test_the_stack_names_installed_executables_and_existing_parameter_files() -> None:
    setup = (REPO_ROOT / "setup.py").read_text()
    for node in stack.NODES:
        assert re.search(rf'"{node.name} = {re.escape(node.module)}:main"', setup), node  # a console script
        for path in node.params_paths(sim=True):
            assert path.is_file(), path
    with pytest.raises(KeyError, match="no node"):
        stack.node("nav_node")


def test_the_run_domain_honours_an_exported_ros_domain_id(tmp_path) -> None:
    import functools

    said: list[str] = []
    run_domain = functools.partial(run_domain_in, lock_dir=tmp_path)
    with run_domain(None, False, {"ROS_DOMAIN_ID": "23"}, said.append) as domain:
        assert domain == 23
        # a second run on the same exported domain is told, not moved elsewhere
        with run_domain(None, False, {"ROS_DOMAIN_ID": "23"}, said.append) as again:
            assert again == 23 and said and "holds ROS domain 23" in said[-1]
    with run_domain(None, False, {}, said.append) as private:  # none exported: a free private one
        assert private in PRIVATE_DOMAINS
        with run_domain(None, True, {"ROS_DOMAIN_ID": "23"}, said.append) as other:
            assert other in PRIVATE_DOMAINS and other != private  # asked for: private, and locked
    with run_domain(7, False, {"ROS_DOMAIN_ID": "23"}, said.append) as explicit:
        assert explicit == 7
    with pytest.raises(ValueError, match="not a domain id"):
        with run_domain(None, False, {"ROS_DOMAIN_ID": "abc"}, said.append):
            pass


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
    got_names, eps = router_episodes_from_mcap(path)
    assert got_names == tuple(names) and len(eps) == 2
    assert [len(e.stamps_ns) for e in eps] == [5, 7]
    np.testing.assert_allclose(eps[0].weights, np.tile([0.7, 0.1, 0.1, 0.1], (5, 1)), atol=1e-6)
    np.testing.assert_allclose(eps[1].weights[1], [0.1, 0.7, 0.1, 0.1], atol=1e-6)
    png = router_plot_from_mcap(path, tmp_path / "router.png", "test")
    assert png is not None and png.stat().st_size > 1000
    with open(png, "rb") as f:
        assert f.read(4) == b"\x89PNG"
    # an MCAP without router weights gives no plot, not an error
    with McapRecorder(tmp_path / "empty.mcap", DEFAULT_TOPICS):
        pass
    assert router_plot_from_mcap(tmp_path / "empty.mcap", tmp_path / "none.png", "x") is None


def test_seed_is_read_from_the_reset_answer() -> None:
    assert episodes.seed_from("reset to seed 1000003") == 1000003
    assert episodes.seed_from("seed=7, task lift_tray") == 7
    assert episodes.seed_from("ok") is None


# ------------------------------------------------------------------ the real stack, scripted policy
def _mof_sim(env: dict[str, str], out: Path, *args: str) -> subprocess.Popen[str]:
    cmd = [sys.executable, "-m", "mof_core.cli", "sim", "--task", "lift_tray", "--policy", "scripted",
           "--out", str(out), *args]
    return subprocess.Popen(cmd, env=env, cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _recorded(mcap: Path) -> tuple[int, float]:
    """Guard latches (transitions into ``latched``) and the peak wrist force in a recording."""
    from mof_ros.recorder import read_messages

    latches, latched, peak = 0, False, 0.0
    for topic, _, msg in read_messages(mcap, ["/wbc/status", "/left_ee/wrench", "/right_ee/wrench"]):
        if topic == "/wbc/status":
            latches += msg.mode == "latched" and not latched
            latched = msg.mode == "latched"
        else:
            f = msg.wrench.force
            peak = max(peak, float(np.linalg.norm([f.x, f.y, f.z])))
    return latches, peak


@pytest.mark.slow
def test_a_scripted_run_on_the_exported_domain_counts_what_the_recording_shows(
        ros_env: dict[str, str], ros_domain_id: int, tmp_path: Path) -> None:
    # the domain is exported (ros_env) and held by this test: mof sim must use it, not a private one
    # 7 s of sim time: long enough for the hands to reach and close on the tray's handles, so the
    # recorded wrenches are not all zero (the simulated wrench is the contacts' only)
    proc = _mof_sim(ros_env, tmp_path / "run", "--episodes", "2", "--episode-time", "7", "--json")
    try:
        wait_for_nodes(ros_domain_id, stack.NODE_NAMES, timeout=240)  # seen from this domain
        out, err = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.communicate(timeout=60)
    logs = {p.stem: p.read_text(errors="replace") for p in (tmp_path / "run" / "logs").glob("*.log")}
    assert proc.returncode == 0, err + "\n".join(logs.values())
    result = json.loads(out)
    assert result["ros_domain_id"] == ros_domain_id and result["policy"] == "scripted" and result["checkpoint"] is None
    assert result["episodes"] == 2 and len(result["per_episode"]) == 2 and result["chunks"] > 0
    latches, peak = _recorded(Path(result["mcap"]))
    assert result["guard_latches"] == latches
    assert result["peak_wrist_force_n"] == pytest.approx(peak, rel=1e-6) and peak > 0
    assert sum(e["guard_latches"] for e in result["per_episode"]) <= latches
    # one controller for the whole run: no restart after the resets (it handles the clock jump)
    assert logs["controller_node"].count("controller at ") == 1, logs["controller_node"]
    assert "sim time went back" not in err
    # a clean stop: no "exception was never retrieved" in this process or a node
    assert NOISE not in err and not any(NOISE in text for text in logs.values())
    assert "Traceback" not in err + "".join(logs.values())
    # no chunk refused and nothing held "in the future", across the start and every reset. Chunks
    # planned on the clock before a reset are dropped by the policy (a recorded main-job run once had
    # 77 refused after its resets); what was already in flight when the clock rewound (a chunk, a
    # wrench, stamped on the old clock) is dropped by the controller as a leftover, quietly (a CI
    # run: "chunk stamped 7.010 s in the future", "right wrench is stamped 7.000 s in the future").
    # The policy's first chunk can reach the controller before the controller's first /clock (its
    # sim clock then reads 0: "chunk stamped 0.540 s in the future"), and the new episode's first
    # chunk before the cycle that notices the rewind ("out-of-order chunk: stamp 0.550 is not newer
    # than the last accepted 6.950"): both are tracked (tests/ros/test_controller_node.py). So is a
    # first chunk whose readings the controller never got, the base standing still ("cannot anchor
    # the chunk in odom: no odometry at t=0.550: the history starts at 1.760", a CI run of stop 18:
    # tests/control/test_controller.py). Counted
    # in refusals ("action chunk refused: …") and in holds, whose reason repeats a refusal
    # ("holding: chunk refused: …") or names a sensor ("holding: joint states are stamped …").
    controller_log = logs["controller_node"].splitlines()
    refused = [line for line in controller_log if "action chunk refused" in line or "holding: chunk refused" in line]
    assert not refused, refused
    future = [line for line in controller_log if "in the future" in line]
    assert not future, future


def test_a_sigkilled_mof_sim_leaves_no_node_running(ros_env: dict[str, str], ros_domain_id: int,
                                                   tmp_path: Path) -> None:
    proc = _mof_sim(ros_env, tmp_path / "run", "--episodes", "1", "--episode-time", "600", "--no-record")
    pids: dict[str, int] = {}
    try:
        assert proc.stderr is not None
        deadline = time.monotonic() + 120
        while not pids:
            line = proc.stderr.readline()
            assert line and time.monotonic() < deadline, f"mof sim printed no start line (exit {proc.poll()})"
            pids = {n: int(p) for n, p in re.findall(r"(\w+_node) \(pid (\d+)\)", line)}
        assert set(pids) == set(stack.NODE_NAMES)
        wait_for_nodes(ros_domain_id, stack.NODE_NAMES, timeout=240)
        assert all(process_alive(p) for p in pids.values())
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    start = time.monotonic()
    try:
        # a liveness timeout, not a speed bound: issue 13 asks for 5 s (measured: docs/loop.md), the rest is
        # margin for a loaded machine; the figure is printed
        while any(process_alive(p) for p in pids.values()):
            assert time.monotonic() - start < 15.0, {n: p for n, p in pids.items() if process_alive(p)}
            time.sleep(0.05)
    finally:
        for pid in pids.values():
            if process_alive(pid):
                os.kill(pid, signal.SIGKILL)
    print(f"all nodes gone {time.monotonic() - start:.2f} s after mof sim's SIGKILL")
