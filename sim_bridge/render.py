"""Offscreen rendering of the robot's cameras on a display-less CPU machine.

Uses MuJoCo's Renderer with the GL backend of ``MUJOCO_GL`` (osmesa by default here: Debian's
libosmesa6; egl works too), which `sim_bridge/__init__.py` defaults before MuJoCo loads. Shadows, reflections and the skybox are off: software rendering
cost grows with what is drawn, and the cameras render only at the camera rate.
"""

from __future__ import annotations

import mujoco
import numpy as np


class CameraRenderer:
    """Renders named cameras of a model to (H, W, 3) uint8 RGB arrays."""

    def __init__(self, model: mujoco.MjModel, cameras: tuple[str, ...], image_size: tuple[int, int]) -> None:
        missing = [c for c in cameras if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, c) < 0]
        if missing:
            raise ValueError(f"model has no camera(s) {missing}; was it loaded with them (SimModelConfig.cameras)?")
        self.cameras = tuple(cameras)
        self.height, self.width = int(image_size[0]), int(image_size[1])
        self._renderer: mujoco.Renderer | None = None
        self.model = model
        if self.cameras:
            self._renderer = mujoco.Renderer(model, self.height, self.width)
            flags = self._renderer.scene.flags
            flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
            flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
            flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False

    def render(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """One image per camera, copied (the renderer reuses its buffer)."""
        images: dict[str, np.ndarray] = {}
        if self._renderer is None:
            return images
        for name in self.cameras:
            self._renderer.update_scene(data, camera=name)
            images[name] = self._renderer.render().copy()
        return images

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
