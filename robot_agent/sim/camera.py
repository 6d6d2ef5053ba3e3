"""The overhead RGB-D camera (Intel RealSense D455-like) of the simulated cell.

Why these numbers: a D455's depth stream covers about 87 x 58 degrees at 16:9-ish sizes (848 x 480, 1280 x
720). MuJoCo renders square pixels from a vertical field of view, so the camera keeps fovy = 58 degrees and
the default render size 424 x 240 (half of 848 x 480) gives ~89 degrees horizontally; ``intrinsics`` returns
the pinhole K for whatever size is rendered. Shadows and reflections are off (a 320 x 240 frame drops from
~30 ms to a few ms), and depth comes back in metres along the optical axis (MuJoCo linearises it).

EGL: ``MUJOCO_GL`` must be set before mujoco is imported anywhere in the process, so this module sets
``egl`` as the default first; on a machine without a GPU, Mesa provides EGL in software.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import math
from typing import Self

import mujoco
import numpy as np

from robot_agent.sim.cell import CAMERA_NAME
from robot_agent.sim.world import SimWorld

DEFAULT_WIDTH = 424
DEFAULT_HEIGHT = 240


def intrinsics(world: SimWorld, width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT) -> np.ndarray:
    """3x3 pinhole K (pixels) of the overhead camera at this render size (square pixels, centred)."""
    fovy = math.radians(float(world.model.cam_fovy[world.model.camera(CAMERA_NAME).id]))
    f = 0.5 * height / math.tan(0.5 * fovy)
    return np.array([[f, 0.0, 0.5 * width], [0.0, f, 0.5 * height], [0.0, 0.0, 1.0]])


def field_of_view_deg(world: SimWorld, width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT
                      ) -> tuple[float, float]:
    """(horizontal, vertical) field of view at this render size."""
    K = intrinsics(world, width, height)
    return (math.degrees(2 * math.atan(0.5 * width / K[0, 0])), math.degrees(2 * math.atan(0.5 * height / K[1, 1])))


def camera_pose(world: SimWorld) -> tuple[np.ndarray, np.ndarray]:
    """World position and rotation of the camera in the OpenCV convention (x right, y down, z forward).

    MuJoCo cameras look along their -z with +y up in the image; OpenCV's optical frame flips y and z.
    """
    cid = world.model.camera(CAMERA_NAME).id
    pos = world.data.cam_xpos[cid].copy()
    R_mj = world.data.cam_xmat[cid].reshape(3, 3)
    R_cv = R_mj @ np.diag([1.0, -1.0, -1.0])
    return pos, R_cv


class RgbdCamera:
    """A reusable renderer for one size; close it (or use ``with``) to free the GL context."""

    def __init__(self, world: SimWorld, width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT) -> None:
        self.world = world
        self.width, self.height = width, height
        self._renderer = mujoco.Renderer(world.model, height=height, width=width)
        self._option = mujoco.MjvOption()
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False

    def render(self) -> tuple[np.ndarray, np.ndarray]:
        """(rgb uint8 HxWx3, depth float32 metres HxW) of the current state."""
        r = self._renderer
        r.disable_depth_rendering()
        r.update_scene(self.world.data, camera=CAMERA_NAME, scene_option=self._option)
        r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        rgb = r.render().copy()
        r.enable_depth_rendering()
        r.update_scene(self.world.data, camera=CAMERA_NAME, scene_option=self._option)
        depth = r.render().astype(np.float32)
        r.disable_depth_rendering()
        return rgb, depth

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None  # type: ignore[assignment]

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def render_rgbd(world: SimWorld, width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT
                ) -> tuple[np.ndarray, np.ndarray]:
    """One RGB-D frame with a throw-away renderer (use :class:`RgbdCamera` for a stream of frames)."""
    with RgbdCamera(world, width, height) as cam:
        return cam.render()
