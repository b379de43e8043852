"""G1 geometry the task templates and filters read from the model: rest poses, link lengths, FK.

Forward kinematics here is MuJoCo's own ``mj_kinematics`` on the same MJCF the JAX tree is built
from (``protos.embodiment.load_model("mjx")``; ``tests/common/kinematics/test_robot.py`` checks
that the two agree). It needs no compilation, so sampling tasks and running filters on clips of
any length never waits for JAX; the post-optimisation, which needs gradients, uses the JAX tree.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING

import numpy as np

from protos import embodiment as emb

if TYPE_CHECKING:  # pragma: no cover
    import mujoco

__all__ = [
    "FOOT_FRAMES",
    "elbow_wrist_length",
    "frame_poses_np",
    "has_frame",
    "nominal_feet",
    "palm_offset",
    "rest_frame_pose",
    "sole_points",
]

FOOT_FRAMES: tuple[str, str] = ("left_ankle_roll_link", "right_ankle_roll_link")
"""The sole frames of the feet (``embodiment.FOOT_SOLE_POINTS`` are given in them)."""


@functools.cache
def _model() -> mujoco.MjModel:
    return emb.load_model("mjx")


def _frame_lookup(model: mujoco.MjModel, name: str) -> tuple[str, int]:
    import mujoco

    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    if bid >= 0:
        return "body", bid
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)
    if sid >= 0:
        return "site", sid
    raise KeyError(f"no body or site named {name!r} in the G1 model")


def has_frame(name: str) -> bool:
    """Whether the G1 model has a body or site called ``name``."""
    try:
        _frame_lookup(_model(), name)
    except KeyError:
        return False
    return True


def frame_poses_np(
    frames: tuple[str, ...], root_pos: np.ndarray, root_quat: np.ndarray, joint_pos: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World poses of named G1 frames along a trajectory, by ``mj_kinematics``.

    Args:
        frames: (K,) body or site names.
        root_pos: (T, 3) pelvis positions, m.
        root_quat: (T, 4) pelvis orientations, w x y z.
        joint_pos: (T, 29) joint angles in ``JOINT_NAMES`` order, rad.

    Returns:
        ``(pos, rot)``: (T, K, 3) positions, m, and (T, K, 3, 3) rotations ``R_world_frame``.
    """
    import mujoco

    model = _model()
    data = mujoco.MjData(model)
    lookup = [_frame_lookup(model, f) for f in frames]
    qpos = np.concatenate([np.atleast_2d(root_pos), np.atleast_2d(root_quat), np.atleast_2d(joint_pos)], -1)
    if qpos.shape[-1] != model.nq:
        raise ValueError(
            f"expected root (T, 3), quat (T, 4), joints (T, 29); got qpos width {qpos.shape[-1]}"
        )
    T, K = qpos.shape[0], len(frames)
    pos = np.empty((T, K, 3))
    rot = np.empty((T, K, 3, 3))
    for t in range(T):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(model, data)
        for k, (kind, i) in enumerate(lookup):
            if kind == "body":
                pos[t, k] = data.xpos[i]
                rot[t, k] = data.xmat[i].reshape(3, 3)
            else:
                pos[t, k] = data.site_xpos[i]
                rot[t, k] = data.site_xmat[i].reshape(3, 3)
    return pos, rot


def sole_points(root_pos: np.ndarray, root_quat: np.ndarray, joint_pos: np.ndarray) -> np.ndarray:
    """Heel and toe points of both feet (``embodiment.FOOT_SOLE_POINTS``), (T, 2 feet, 2 points, 3), m."""
    pos, rot = frame_poses_np(FOOT_FRAMES, root_pos, root_quat, joint_pos)
    sole = np.array([emb.FOOT_SOLE_POINTS["heel"], emb.FOOT_SOLE_POINTS["toe"]])
    return pos[:, :, None, :] + np.einsum("tfij,pj->tfpi", rot, sole)


@functools.cache
def _rest(frame: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    g = emb.g1()
    pos, rot = frame_poses_np(
        (frame,),
        np.array([[0.0, 0.0, g.default_root_height]]),
        np.array([[1.0, 0.0, 0.0, 0.0]]),
        g.default_pos[None],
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
    pos, _ = frame_poses_np(
        ("right_elbow_link", "right_wrist_yaw_link"),
        np.zeros((1, 3)),
        np.array([[1.0, 0.0, 0.0, 0.0]]),
        np.zeros((1, emb.NUM_JOINTS)),
    )
    return float(np.linalg.norm(pos[0, 1] - pos[0, 0]))


@functools.cache
def _palm(side: str) -> tuple[float, float, float]:
    import mujoco

    model = _model()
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
