"""G1 geometry the task templates and filters read from the model: rest poses, link lengths, FK.

Forward kinematics here is ``kinematics.keypoints.frame_poses`` with its ``"mujoco"`` engine
(``mj_kinematics`` on the same MJCF the JAX tree is built from;
``tests/common/kinematics/test_robot.py`` checks that the two agree). It needs no compilation, so
sampling tasks and running filters on clips of any length never waits for JAX; the
post-optimisation, which needs gradients, uses the JAX tree.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING

import numpy as np

from protos import embodiment as emb
from services.common.kinematics.keypoints import frame_poses, mujoco_model

if TYPE_CHECKING:  # pragma: no cover
    pass

__all__ = [
    "FOOT_FRAMES",
    "elbow_wrist_length",
    "nominal_feet",
    "palm_offset",
    "rest_frame_pose",
    "sole_points",
]

FOOT_FRAMES: tuple[str, str] = ("left_ankle_roll_link", "right_ankle_roll_link")
"""The sole frames of the feet (``embodiment.FOOT_SOLE_POINTS`` are given in them)."""


def sole_points(root_pos: np.ndarray, root_quat: np.ndarray, joint_pos: np.ndarray) -> np.ndarray:
    """Heel and toe points of both feet (``embodiment.FOOT_SOLE_POINTS``), (T, 2 feet, 2 points, 3), m."""
    pos, rot = frame_poses(FOOT_FRAMES, root_pos, root_quat, joint_pos, engine="mujoco")
    sole = np.array([emb.FOOT_SOLE_POINTS["heel"], emb.FOOT_SOLE_POINTS["toe"]])
    return pos[:, :, None, :] + np.einsum("tfij,pj->tfpi", rot, sole)


@functools.cache
def _rest(frame: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    g = emb.g1()
    pos, rot = frame_poses(
        (frame,),
        np.array([[0.0, 0.0, g.default_root_height]]),
        np.array([[1.0, 0.0, 0.0, 0.0]]),
        g.default_pos[None],
        engine="mujoco",
    )
    return tuple(pos[0, 0]), tuple(rot[0, 0].ravel())


def rest_frame_pose(frame: str) -> tuple[np.ndarray, np.ndarray]:
    """Pose of a G1 frame in the start frame when the robot stands in its default pose.

    The default pose is the ``knees_bent`` keyframe (``G1Embodiment.default_pos``) with the pelvis
    at ``(0, 0, default_root_height)`` facing +x: the pose every clip is assumed to start near.

    Returns:
        ``(pos, rot)``: (3,) position, m, and (3, 3) rotation.
    """
    p, r = _rest(frame)
    return np.array(p), np.array(r).reshape(3, 3)


def nominal_feet() -> dict[str, tuple[float, float, float]]:
    """Start-frame positions of the ``left_foot`` / ``right_foot`` keypoints in the default stance.

    The feature keypoints of the feet (``embodiment.FEATURE_KEYPOINTS``) at :func:`rest_frame_pose`,
    lowered so that the lowest sole point is on the floor (z = 0): (0.00, ±0.12, 0.04) m for the
    Menagerie G1.
    """
    keypoint_frame = dict(emb.FEATURE_KEYPOINTS)
    out = {}
    for name in ("left_foot", "right_foot"):
        pos, rot = rest_frame_pose(keypoint_frame[name])
        sole = min(float((rot @ np.array(p))[2]) for p in emb.FOOT_SOLE_POINTS.values())
        out[name] = (float(pos[0]), float(pos[1]), float(-sole))
    return out


@functools.cache
def elbow_wrist_length() -> float:
    """G1 elbow → wrist link length l, m: ``right_elbow_link`` to ``right_wrist_yaw_link`` at the zero pose.

    (0.184 m for the Menagerie G1.) The appendix's side-grasp elbow condition uses it.
    """
    pos, _ = frame_poses(
        ("right_elbow_link", "right_wrist_yaw_link"),
        np.zeros((1, 3)),
        np.array([[1.0, 0.0, 0.0, 0.0]]),
        np.zeros((1, emb.NUM_JOINTS)),
        engine="mujoco",
    )
    return float(np.linalg.norm(pos[0, 1] - pos[0, 0]))


@functools.cache
def _palm(side: str) -> tuple[float, float, float]:
    import mujoco

    model = mujoco_model()
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"{side}_palm")
    if sid < 0:
        raise KeyError(f"the G1 model has no {side}_palm site")
    p = model.site_pos[sid]
    return float(p[0]), float(p[1]), float(p[2])


def palm_offset(side: str = "right") -> np.ndarray:
    """(3,) offset of the ``<side>_palm`` site in the ``<side>_wrist_yaw_link`` frame, m.

    Menagerie puts it 8 cm along the hand's x axis. Task templates put grasped objects and handles
    at the palm.
    """
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    return np.array(_palm(side))
