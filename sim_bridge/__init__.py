"""MuJoCo stand-in for the RB-Y1: model loading, cameras, F/T sensing, tasks, scripted demos, node.

MuJoCo picks its GL backend when it is first imported, so the display-less default (OSMesa,
Debian's libosmesa6) is set here, before any submodule imports mujoco; set MUJOCO_GL=egl (or
glfw on a desktop) to choose another.
"""

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"] if os.environ["MUJOCO_GL"] != "glfw" else "")
if not os.environ["PYOPENGL_PLATFORM"]:
    del os.environ["PYOPENGL_PLATFORM"]
