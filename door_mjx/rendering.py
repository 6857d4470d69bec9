"""RGB frames of the door scene from a fixed camera (MuJoCo's offscreen renderer): the render command's
videos and the Gymnasium envs' ``render()``."""

from __future__ import annotations

import ctypes.util
import os


def choose_gl() -> str:
    """Set ``MUJOCO_GL`` for a headless machine unless the user chose one; returns the value in force."""
    if not os.environ.get("MUJOCO_GL"):
        os.environ["MUJOCO_GL"] = "egl" if ctypes.util.find_library("EGL") else "osmesa"
    return os.environ["MUJOCO_GL"]


def render_frames(physics, world, qpos, width: int = 480, height: int = 360, captions=None):
    """RGB frames ``[T, height, width, 3]`` (uint8) of the scene at each row of ``qpos``, from a camera fixed
    on the handle; ``captions[t]`` is written on frame t when given."""
    import mujoco
    import numpy as np
    from PIL import Image, ImageDraw

    from door_mjx import scene

    m, ids = scene.build_model(physics)
    scene.apply_world_mujoco(m, world, ids, physics)
    m.vis.global_.offwidth, m.vis.global_.offheight = max(width, 64), max(height, 64)
    d = mujoco.MjData(m)
    d.qpos[:] = qpos[0]
    mujoco.mj_forward(m, d)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    # Looking at the handle from the robot's side and a little above, so that hook, handle and the swing
    # of the door are all in view; the camera does not follow the door.
    cam.lookat[:] = d.xpos[ids.handle_body] + np.array([0.25, 0.0, -0.1])
    cam.distance, cam.azimuth, cam.elevation = 2.0, 150.0, -20.0
    frames = []
    with mujoco.Renderer(m, height, width) as renderer:
        for t in range(len(qpos)):
            d.qpos[:] = qpos[t]
            mujoco.mj_forward(m, d)
            renderer.update_scene(d, camera=cam)
            img = renderer.render()
            if captions is not None:
                pil = Image.fromarray(img)
                ImageDraw.Draw(pil).text((6, 4), captions[t], fill=(255, 255, 0))
                img = np.asarray(pil)
            frames.append(img)
    return np.stack(frames)
