"""sim_bridge.render on this display-less machine: real, distinct, non-blank camera images."""

from __future__ import annotations

import numpy as np
import pytest

from sim_bridge.model import CAMERA_NAMES, SimModelConfig
from sim_bridge.sim_env import SimEnv


def test_cameras_render_non_blank_distinct_images() -> None:
    env = SimEnv("lift_tray", SimModelConfig(image_size=(48, 64)))
    try:
        obs = env.reset(seed=1)
        images = [obs[f"images/{c}"] for c in CAMERA_NAMES]
        for cam, img in zip(CAMERA_NAMES, images):
            assert img.shape == (48, 64, 3) and img.dtype == np.uint8
            assert img.std() > 10.0, f"{cam} is blank"
            assert len(np.unique(img.reshape(-1, 3), axis=0)) > 20, f"{cam} is flat"
        assert not np.array_equal(images[0], images[1]) and not np.array_equal(images[1], images[2])
        # The head camera sees the tray (blue) on the table: the scene, not just the robot.
        head = images[0].astype(int)
        blue = (head[..., 2] > head[..., 0] + 60) & (head[..., 2] > 120)
        assert blue.sum() > 20
        # Rendering is a function of the state: same state, same image.
        assert np.array_equal(env.render()["head"], obs["images/head"])
    finally:
        env.close()


def test_renderer_refuses_unknown_camera() -> None:
    from sim_bridge.model import load_model
    from sim_bridge.render import CameraRenderer

    model = load_model(SimModelConfig(cameras=()))
    with pytest.raises(ValueError, match="no camera"):
        CameraRenderer(model, ("head",), (32, 32))
