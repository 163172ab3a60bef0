"""An ActionChunk and a RouterWeights published by one OS process arrive intact in another
(real rclpy, real FastDDS on loopback)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from tests.ros.rosutil import REPO_ROOT, stop_process

pytestmark = pytest.mark.ros
HELPER = str(REPO_ROOT / "tests" / "ros" / "_pubsub.py")


def test_chunk_and_router_weights_cross_processes(ros_env: dict[str, str]) -> None:
    rng = np.random.default_rng(7)
    horizon, dim, steps, experts = 16, 20, 16, 4
    actions = rng.normal(size=horizon * dim).astype(np.float32)
    per_step = rng.dirichlet(np.ones(experts), size=steps).astype(np.float32)
    spec = {
        "chunk": {"stamp": [12, 345_000_000], "dt": 0.2, "horizon": horizon, "action_dim": dim,
                  "channel_names": [f"ch{i}" for i in range(dim)], "actions": actions.tolist()},
        "weights": {"stamp": [12, 345_000_000], "expert_names": ["base_rel", "left", "right", "rel_traj"],
                    "weights": per_step[-4:].mean(axis=0).tolist(), "per_step": per_step.ravel().tolist(),
                    "steps": steps, "mode": "router"},
    }
    pub = subprocess.Popen([sys.executable, HELPER, "publish", json.dumps(spec)], env=ros_env,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        sub = subprocess.run([sys.executable, HELPER, "receive", "{}"], env=ros_env,
                             capture_output=True, text=True, timeout=60)
    finally:
        stop_process(pub)
    assert sub.returncode == 0, sub.stderr
    got = json.loads(sub.stdout.strip().splitlines()[-1])
    c, w = got["chunk"], got["weights"]
    assert c["stamp"] == [12, 345_000_000] and c["dt"] == 0.2 and c["frame_id"] == "base"
    assert (c["horizon"], c["action_dim"]) == (horizon, dim)
    assert c["channel_names"] == spec["chunk"]["channel_names"]
    # float32 on the wire: bit-exact after the round trip.
    np.testing.assert_array_equal(np.asarray(c["actions"], dtype=np.float32), actions)
    assert w["expert_names"] == spec["weights"]["expert_names"] and w["mode"] == "router" and w["steps"] == steps
    np.testing.assert_array_equal(np.asarray(w["per_step"], dtype=np.float32), per_step.ravel())
    assert abs(sum(w["weights"]) - 1.0) < 1e-5
