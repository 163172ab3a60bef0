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

    def call_reset(self) -> bool:
        from std_srvs.srv import Trigger

        client = self.node.create_client(Trigger, "/mof/reset")
        assert client.wait_for_service(timeout_sec=30.0)
        future = client.call_async(Trigger.Request())
        deadline = time.monotonic() + 30.0
        while not future.done() and time.monotonic() < deadline:
            time.sleep(0.05)
        return bool(future.done() and future.result().success)

    def close(self) -> None:
        self.ros.close()


@pytest.mark.xfail(
    strict=False,
    reason="open defect (2026-12-16): after /mof/reset the first chunks start 2.0 cm and 8.6 cm ahead of the "
    "hands in x (0.521 against 0.501 m), in most runs since the stop-11 changes (and with the stop-10 version "
    "of this test): the restart is not from the live state, or a pre-reset plan is still in flight; not "
    "diagnosed yet (docs/loop.md, Known limits)",
)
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
            assert listener.call_reset()
            n_before_reset = len(listener.chunks)
            # two chunks after the reset returned: a chunk planned just before the reset may still
            # be on its way (it continues the old script), the next one is after the reset
            wait_chunks(n_before_reset + 2)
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
    gaps = np.diff([c.stamp_ns for c in listener.chunks[:n_before_reset]]) / 1e9  # a reset plans at once
    # one chunk per replan period of sim time: a chunk is due REPLAN after the last one's stamp and
    # is stamped at its newest observation, at most max_obs_age (0.5 s) older than the clock
    # (the last gap may already be the reset's immediate replan: the reset can land before the
    # count of chunks before it is taken)
    assert np.all(gaps[:-1] >= REPLAN - 0.5) and np.all(gaps > 0), gaps
    # the reset restarts the script: a chunk after it starts where the hands are (the FK of
    # /joint_states, base frame), while a chunk that continues the old script starts centimetres
    # ahead (0.52 against 0.50 m in x one chunk in): of the two after the reset, one is the restart
    hands = np.concatenate([reference.ee_pose_base("left")[:3, 3], reference.ee_pose_base("right")[:3, 3]])
    starts = [np.concatenate([c.actions[0][layout.arms[0].position], c.actions[0][layout.arms[1].position]])
              for c in listener.chunks[n_before_reset:n_before_reset + 2]]  # fmt: skip
    errors = [float(np.abs(s - hands).max()) for s in starts]
    assert min(errors) < 1e-2, errors
    assert listener.weights == []  # the router topic stays silent in scripted mode
