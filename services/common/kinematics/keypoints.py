"""World poses of named G1 frames (bodies or sites): the one function every service calls.

:func:`frame_poses` has two engines with the same contract:

- ``"jax"`` (default): the JAX kinematic tree (``robot.g1_tree``), float32, batches padded to
  power-of-two buckets (or evaluated in fixed ``chunk``-frame pieces) so it compiles once per
  frame set and bucket — for large batches and anything already on the JAX side.
- ``"mujoco"``: ``mj_kinematics`` on the G1 model, float64, one frame at a time — compiles
  nothing, for a few clips (filters, checks, tests).
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Literal

import jax
import jax.numpy as jnp
import numpy as np

from protos import embodiment
from services.common.kinematics.robot import KinematicTree, g1_tree

if TYPE_CHECKING:  # pragma: no cover
    import mujoco

__all__ = ["Engine", "feature_keypoint_poses", "frame_poses", "has_frame", "mujoco_model"]

Engine = Literal["jax", "mujoco"]
"""Which forward kinematics :func:`frame_poses` runs."""


@functools.cache
def mujoco_model() -> mujoco.MjModel:
    """The G1 MuJoCo model of the ``"mujoco"`` engine (``embodiment.load_model("mjx")``), cached."""
    return embodiment.load_model("mjx")


def _mj_lookup(model: mujoco.MjModel, name: str) -> tuple[str, int]:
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
        _mj_lookup(mujoco_model(), name)
    except KeyError:
        return False
    return True


def _mujoco_poses(
    frames: tuple[str, ...], root_pos: np.ndarray, root_quat: np.ndarray, joint_pos: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    import mujoco

    model = mujoco_model()
    data = mujoco.MjData(model)
    lookup = [_mj_lookup(model, f) for f in frames]
    lead = np.shape(joint_pos)[:-1]
    qpos = np.concatenate(
        [
            np.reshape(root_pos, (-1, 3)),
            np.reshape(root_quat, (-1, 4)),
            np.reshape(joint_pos, (-1, np.shape(joint_pos)[-1])),
        ],
        -1,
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
    return pos.reshape(*lead, K, 3), rot.reshape(*lead, K, 3, 3)


@functools.partial(jax.jit, static_argnames=("indices",))
def _frame_poses(
    tree: KinematicTree,
    indices: tuple[int, ...],
    root_pos: jax.Array,
    root_quat: jax.Array,
    joint_pos: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    pos, rot = tree.fk_batched(root_pos, root_quat, joint_pos)
    idx = jnp.asarray(indices)
    return pos[..., idx, :], rot[..., idx, :, :]


def _bucket(n: int) -> int:
    """Padded batch size: the next power of two ≥ 64, so FK compiles once per bucket, not per length."""
    return max(64, 1 << (max(n, 1) - 1).bit_length())


def _pad(a: np.ndarray, m: int, fill: np.ndarray | None = None) -> np.ndarray:
    out = np.empty((m, *a.shape[1:]), dtype=a.dtype)
    out[: len(a)] = a
    out[len(a) :] = 0.0 if fill is None else fill
    return out


def frame_poses(
    frames: tuple[str, ...],
    root_pos: np.ndarray,
    root_quat: np.ndarray,
    joint_pos: np.ndarray,
    tree: KinematicTree | None = None,
    *,
    engine: Engine = "jax",
    chunk: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """World positions and rotations of named frames for a batch of configurations.

    Args:
        frames: (K,) body or site names of the G1 model.
        root_pos: (..., 3) pelvis positions, m.
        root_quat: (..., 4) pelvis orientations, w, x, y, z.
        joint_pos: (..., 29) joint angles in ``JOINT_NAMES`` order, rad.
        tree: Kinematic tree of the ``"jax"`` engine; the cached G1 tree by default.
        engine: ``"jax"`` or ``"mujoco"`` (module doc).
        chunk: ``"jax"`` only: evaluate (T, ...) inputs in pieces of this many frames (the last
            one padded by repeating a frame), so every length compiles one shape.

    Returns:
        ``(pos, rot)``: (..., K, 3) positions in m and (..., K, 3, 3) rotations ``R_world_frame``,
        float64 arrays.

    Raises:
        ValueError: ``joint_pos`` is not (..., 29).
        KeyError: a frame the model does not have.
    """
    joint_pos = np.asarray(joint_pos)
    if joint_pos.shape[-1] != embodiment.NUM_JOINTS:
        raise ValueError(f"joint_pos: expected (..., {embodiment.NUM_JOINTS}), got {joint_pos.shape}")
    if engine == "mujoco":
        return _mujoco_poses(frames, root_pos, root_quat, joint_pos)
    if chunk is not None:
        T = int(np.shape(root_pos)[0])
        pos_out, rot_out = [], []
        for a in range(0, T, chunk):
            idx = np.minimum(np.arange(a, a + chunk), T - 1)
            pos, rot = frame_poses(frames, root_pos[idx], root_quat[idx], joint_pos[idx], tree)
            keep = min(chunk, T - a)
            pos_out.append(pos[:keep])
            rot_out.append(rot[:keep])
        return np.concatenate(pos_out), np.concatenate(rot_out)
    tree = tree or g1_tree()
    indices = tuple(int(i) for i in tree.frame_indices(list(frames)))
    lead = joint_pos.shape[:-1]
    n = int(np.prod(lead)) if lead else 1
    m = _bucket(n)
    rp = _pad(np.asarray(root_pos, np.float32).reshape(n, 3), m)
    rq = _pad(np.asarray(root_quat, np.float32).reshape(n, 4), m, fill=np.array([1.0, 0.0, 0.0, 0.0]))
    jp = _pad(joint_pos.astype(np.float32).reshape(n, -1), m)
    pos, rot = _frame_poses(tree, indices, jnp.asarray(rp), jnp.asarray(rq), jnp.asarray(jp))
    pos = np.asarray(pos)[:n].reshape(*lead, len(indices), 3)
    rot = np.asarray(rot)[:n].reshape(*lead, len(indices), 3, 3)
    return np.asarray(pos, dtype=np.float64), np.asarray(rot, dtype=np.float64)


def feature_keypoint_poses(
    root_pos: np.ndarray, root_quat: np.ndarray, joint_pos: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Poses of the 22 feature keypoints (``embodiment.FEATURE_KEYPOINTS``): (..., 22, 3), (..., 22, 3, 3)."""
    frames = tuple(f for _, f in embodiment.FEATURE_KEYPOINTS)
    return frame_poses(frames, root_pos, root_quat, joint_pos)
