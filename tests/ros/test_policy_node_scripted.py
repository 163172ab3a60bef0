"""policy_node in scripted mode against sim_bridge_node (real processes): the task's object poses
arrive on /mof/object_poses in the base frame, and the scripted demonstrator's chunks arrive on
/mof/action_chunk exactly as a learned policy's (horizon, dt, frame, channels, replan period),
with /mof/router_weights silent."""

from __future__ import annotations

import time

import numpy as np
import pytest

from mof_ros import messages as m
from tests.ros.rosutil import REPO_ROOT, RosProbe, executable, processes, read_logs

pytestmark = pytest.mark.ros
CONFIG = REPO_ROOT / "config"
SEED = 4
REPLAN = 0.8


class Listener:
    """ActionChunk, RouterWeights, ObjectPoses and Odometry stamps, collected in this process."""

    def __init__(self, domain_id: int) -> None:
        from mof_msgs.msg import ActionChunk, ObjectPoses, RouterWeights
        from nav_msgs.msg import Odometry

        self.ros = RosProbe(domain_id, "mof_test_scripted_listener")
        self.node = self.ros.node
        self.chunks: list[m.ActionChunkData] = []
        self.weights: list[object] = []
        self.objects: list[m.ObjectPosesData] = []
        self.odom_stamps: set[int] = set()
        self.node.create_subscription(ActionChunk, "/mof/action_chunk", lambda msg: self.chunks.append(m.action_chunk_from_msg(msg)), 10)
        self.node.create_subscription(RouterWeights, "/mof/router_weights", self.weights.append, 10)
        self.node.create_subscription(ObjectPoses, "/mof/object_poses", lambda msg: self.objects.append(m.object_poses_from_msg(msg)), 50)
        self.node.create_subscription(Odometry, "/odom", lambda msg: self.odom_stamps.add(m.stamp_to_ns(msg.header.stamp)), 50)
        self.ros.spin_in_background()

    def call_reset(self) -> tuple[bool, int]:
        """Call /mof/reset: whether it succeeded, and how many chunks had arrived when the request
        was sent (every later one may be the restart: the node plans it as soon as the reset is
        handled, and it can arrive before the reply is seen here)."""
        from std_srvs.srv import Trigger

        client = self.node.create_client(Trigger, "/mof/reset")
        assert client.wait_for_service(timeout_sec=30.0)
        sent_after = len(self.chunks)
        future = client.call_async(Trigger.Request())
        deadline = time.monotonic() + 30.0
        while not future.done() and time.monotonic() < deadline:
            time.sleep(0.05)
        return bool(future.done() and future.result().success), sent_after

    def close(self) -> None:
        self.ros.close()


def test_scripted_policy_node_plans_from_the_live_state_of_the_simulator(ros_env, ros_domain_id, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from mof_core.action_space import ActionLayout
    from sim_bridge.model import SimModelConfig
    from sim_bridge.sim_env import SimEnv

    reference = SimEnv("lift_tray", SimModelConfig(cameras=()))
    reference.reset(SEED)  # the episode the node starts with; nothing commands the robot here
    sim = [executable("sim_bridge_node"), "--ros-args", "--params-file", str(CONFIG / "sim_bridge.yaml"),
           "-p", "task:=lift_tray", "-p", "low_dim:=true", "-p", f"seed:={SEED}"]
    policy = [executable("policy_node"), "--ros-args", "--params-file", str(CONFIG / "policy.yaml"),
              "-p", "use_sim_time:=true", "-p", "policy:=scripted", "-p", "task:=lift_tray",
              "-p", f"replan_period:={REPLAN}", "-p", "num_threads:=1"]
    listener = Listener(ros_domain_id)
    try:
        with processes(sim, policy, env=ros_env, log_dir=tmp_path / "logs") as procs:
            deadline = time.monotonic() + 120.0
            def wait_chunks(n: int) -> None:
                while len(listener.chunks) < n:
                    assert all(p.poll() is None for p in procs), read_logs(tmp_path / "logs")
                    assert time.monotonic() < deadline, f"{len(listener.chunks)} chunks\n" + read_logs(tmp_path / "logs")
                    time.sleep(0.2)

            wait_chunks(3)
            # a new episode restarts the script from the live state (the first chunks may have gone
            # out before this listener was discovered, so the restart is the chunk to check)
            reset, n_before_reset = listener.call_reset()
            assert reset
            # two chunks after the reply: the restart is planned as soon as the reset is handled
            # (it may arrive before the reply does), and a chunk planned just before the reset may
            # still be on its way (it continues the old script), so the restart is one of the chunks
            # from the request on, at the latest the second after the reply
            wait_chunks(len(listener.chunks) + 2)
    finally:
        listener.close()
    logs = read_logs(tmp_path / "logs")
    assert "Traceback" not in logs, logs
    assert "loaded the scripted demonstrator of lift_tray" in logs, logs

    # object poses: the task's objects, in the base frame, stamped like /odom
    assert listener.objects, logs
    first = listener.objects[0]
    assert first.frame_id == "base" and first.names == reference.task.objects
    truth = reference.object_poses_base()
    for name, pose in zip(first.names, first.poses):
        np.testing.assert_allclose(pose[:3, 3], truth[name][:3, 3], atol=5e-3)
        np.testing.assert_allclose(pose[:3, :3], truth[name][:3, :3], atol=2e-2)
    assert {o.stamp_ns for o in listener.objects} & listener.odom_stamps

    # chunks: what a learned policy sends, from the live state, no router weights
    layout = ActionLayout.bimanual()
    for chunk in listener.chunks:
        assert chunk.horizon == 16 and chunk.action_dim == 20 and chunk.dt == pytest.approx(0.2)
        assert chunk.frame_id == "base" and chunk.channel_names == tuple(layout.channel_names)
        assert np.all(np.isfinite(chunk.actions))
    # the reset restarts the script: a chunk after it starts where the hands are (the FK of
    # /joint_states, base frame), while a chunk that continues a script starts centimetres ahead
    # (0.52 against 0.50 m in x one replan in, 0.59 two in): the first such chunk from the request
    # on is the restart
    hands = np.concatenate([reference.ee_pose_base("left")[:3, 3], reference.ee_pose_base("right")[:3, 3]])
    starts = [np.concatenate([c.actions[0][layout.arms[0].position], c.actions[0][layout.arms[1].position]])
              for c in listener.chunks]  # fmt: skip
    errors = [float(np.abs(s - hands).max()) for s in starts]
    after = [i for i in range(n_before_reset, len(errors)) if errors[i] < 1e-2]
    assert after, errors[n_before_reset:]
    restart = after[0]
    stamps = [c.stamp_ns for c in listener.chunks]
    # nothing planned before the reset goes out after the restart: the stamps only grow
    assert np.all(np.diff(stamps) > 0), np.diff(stamps) / 1e9
    # one chunk per replan period of sim time, before the reset and after the restart: a chunk is
    # due REPLAN after the last one's stamp and is stamped at its newest observation, at most
    # max_obs_age (0.5 s) older than the clock (the restart itself is planned at once)
    for run in (stamps[:restart], stamps[restart:]):
        gaps = np.diff(run) / 1e9
        assert np.all(gaps >= REPLAN - 0.5), gaps
    assert listener.weights == []  # the router topic stays silent in scripted mode
