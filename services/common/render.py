"""Offscreen MuJoCo renders of G1 motion as animated GIFs (Pillow; no ffmpeg dependency).

One camera convention for every GIF the project writes (the sim robot's video, the trainer's
evaluation rollout, the demo report's reference clips): a free camera ``CAMERA_DISTANCE_M`` from
the pelvis, azimuth ``CAMERA_AZIMUTH_DEG``, elevation ``CAMERA_ELEVATION_DEG``, following the
pelvis. Headless machines need an offscreen GL (``MUJOCO_GL=egl`` or ``osmesa``, read when mujoco
is first imported; ``protos/__init__.py`` defaults it to EGL without a display); a missing one
raises :class:`RenderUnavailable` instead of crashing the caller.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

import mujoco
import numpy as np

from protos.embodiment import JOINT_NAMES, load_model
from protos.errors import InvalidInput
from protos.trajectory import RobotTrajectory

__all__ = [
    "CAMERA_AZIMUTH_DEG",
    "CAMERA_DISTANCE_M",
    "CAMERA_ELEVATION_DEG",
    "RenderUnavailable",
    "render_gif",
    "render_trajectory_gif",
]

logger = logging.getLogger(__name__)

CAMERA_DISTANCE_M = 3.0
"""Camera distance from the pelvis, m."""
CAMERA_AZIMUTH_DEG = 135.0
"""Camera azimuth, degrees (MuJoCo's convention: 135 looks at the robot's front-left)."""
CAMERA_ELEVATION_DEG = -15.0
"""Camera elevation, degrees (negative: from above)."""


class RenderUnavailable(RuntimeError):
    """No offscreen OpenGL context could be made on this machine."""


def _renderer(model: mujoco.MjModel, size: tuple[int, int]) -> mujoco.Renderer:
    width, height = size
    try:
        return mujoco.Renderer(model, height, width)
    except Exception as exc:  # every GL backend failure surfaces differently
        raise RenderUnavailable(
            f"no offscreen OpenGL ({os.environ.get('MUJOCO_GL', 'default')}): {exc}"
        ) from exc


def render_gif(
    model: mujoco.MjModel,
    qpos: Sequence[np.ndarray],
    path: Path,
    fps: float = 25.0,
    size: tuple[int, int] = (320, 240),
    track_body: str = "pelvis",
    mocap: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
) -> Path:
    """Render one frame per ``qpos`` row of ``model`` and write them to ``path`` (``.gif``).

    Args:
        model: The compiled model the poses belong to.
        qpos: (nq,) poses, one per frame.
        path: Output ``.gif``.
        fps: Playback rate of the GIF.
        size: (width, height) in pixels.
        track_body: Body the camera follows.
        mocap: Per frame, (mocap_pos (nmocap, 3), mocap_quat (nmocap, 4)) to place mocap bodies.

    Raises:
        InvalidInput: Not a ``.gif`` path, no frame, or a pose of the wrong size.
        RenderUnavailable: No offscreen GL.
    """
    from PIL import Image

    if path.suffix.lower() != ".gif":
        raise InvalidInput("video", f"{path.name}: only .gif is supported (Pillow; no ffmpeg dependency)")
    if len(qpos) == 0:
        raise InvalidInput("video", "no frame to render")
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, track_body)
    renderer = _renderer(model, size)
    data = mujoco.MjData(model)
    camera = mujoco.MjvCamera()
    camera.distance, camera.elevation, camera.azimuth = (
        CAMERA_DISTANCE_M,
        CAMERA_ELEVATION_DEG,
        CAMERA_AZIMUTH_DEG,
    )
    option = mujoco.MjvOption()
    if not np.any(model.geom_group == 2):  # a model without visual meshes (the trainer's): show colliders
        option.geomgroup[3] = 1
    frames = []
    try:
        for i, q in enumerate(qpos):
            q = np.asarray(q, dtype=np.float64)
            if q.shape != (model.nq,):
                raise InvalidInput(
                    "video", f"frame {i}: qpos has shape {q.shape}, the model has nq={model.nq}"
                )
            data.qpos[:] = q
            if mocap is not None and model.nmocap:
                data.mocap_pos[:], data.mocap_quat[:] = mocap[i]
            mujoco.mj_forward(model, data)
            camera.lookat[:] = data.xpos[max(body, 0)]
            renderer.update_scene(data, camera, scene_option=option)
            frames.append(Image.fromarray(renderer.render()).quantize(colors=128))
    finally:
        renderer.close()
    path.parent.mkdir(parents=True, exist_ok=True)
    first, *rest = frames
    first.save(path, save_all=True, append_images=rest, duration=round(1000 / fps), loop=0)
    logger.info("wrote %d frames to %s", len(frames), path)
    return path


def render_trajectory_gif(
    traj: RobotTrajectory, path: Path, fps: float = 25.0, size: tuple[int, int] = (320, 240)
) -> Path:
    """A RobotTrajectory played on the G1 scene (floor, lights), resampled to ``fps``.

    Raises:
        InvalidInput: see :func:`render_gif`.
        RenderUnavailable: No offscreen GL.
    """
    clip = traj if np.isclose(traj.fps, fps) else traj.resample(fps)
    model = load_model("mjx", scene=True)
    adr = [model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in JOINT_NAMES]
    poses = []
    for f in range(clip.num_frames):
        q = model.qpos0.copy()
        q[:3], q[3:7], q[adr] = clip.root_pos[f], clip.root_quat[f], clip.joint_pos[f]
        poses.append(q)
    return render_gif(model, poses, path, fps=fps, size=size)
