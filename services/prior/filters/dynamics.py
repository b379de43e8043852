"""Dynamic feasibility of a reference: where the ground would have to push (centre of pressure).

A kinematic reference says nothing about forces, but a floating-base robot can only move its body
with what the floor gives it. MuJoCo's inverse dynamics (``mj_inverse``) on the G1 without contacts
or constraints returns, in the free joint's rows of ``qfrc_inverse``, the generalised force that
the world must apply to the pelvis for the trajectory's accelerations to happen: the ground
reaction the feet would need. The floor can only push, and only through the soles, so that wrench
is realisable only if its centre of pressure (CoP; on flat ground the zero-moment point) lies in
the support polygon — the convex hull of the sole corners touching the floor. A reference whose
CoP leaves the polygon asks the tracker for a motion no balance controller can follow; the
``dynamics`` filter of ``services.prior.filters.registry`` rejects it.

Method, per clip:

1. ``qpos`` per frame: root position, root quaternion (w x y z), the 29 joints — the model's qpos
   order, checked against ``embodiment.JOINT_NAMES`` when the model is built.
2. Half-step velocities ``v[t+½] = mj_differentiatePos(q[t], q[t+1]) · fps`` (the free joint's
   angular part is the body-frame angular velocity MuJoCo expects), Gaussian-smoothed in time
   (``smoothing_s``); ``qvel[t]`` is the mean of the two half steps around frame t,
   ``qacc[t] = (v[t+½] − v[t−½]) · fps``; the first and last frame repeat their neighbour's
   acceleration.
3. ``mj_inverse`` with contacts and constraints disabled: ``qfrc_inverse[0:3]`` is the world force
   ``F``, ``qfrc_inverse[3:6]`` the torque about the pelvis origin in the pelvis frame; the world
   moment about the world origin is ``M = R_world_pelvis · τ + p_pelvis × F``.
4. CoP on the floor (z = 0) from ``F`` and ``M`` (:func:`centre_of_pressure`); sole corners of the
   feet's ``foot_box`` colliders below ``contact_height_m`` span the support polygon
   (:func:`convex_hull`), and the CoP's signed distance to it (:func:`polygon_signed_distance`,
   positive inside) must be at least ``margin_m``.

A frame passes when a sole touches the floor, the floor pushes (``F_z > 0``) and the CoP is inside
by the margin; a frame with no sole on the floor (flight) passes only when the motion is ballistic,
``|F| ≤ flight_force_share · m g`` — anything else would need a push from nowhere. The clip's
measured value is the share of frames that pass.

Known limits: the support polygon is the rectangular ``foot_box`` (x −0.05…0.13 m, y ±0.03 m in the
ankle-roll frame, as ``embodiment.FOOT_SOLE_POINTS``), while the trainer's floor contacts are the
three foot capsules (a narrower heel); forces on the hands (a held box, a drawer) are not modelled,
so a clip that leans on an object reads as infeasible; friction (the horizontal force against
``μ F_z``) is not checked.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from protos import embodiment as emb
from protos.errors import InvalidInput
from protos.metrics import SKATE_HEIGHT_M
from protos.trajectory import RobotTrajectory

if TYPE_CHECKING:  # pragma: no cover
    import mujoco

__all__ = [
    "DynamicsParams",
    "DynamicsReport",
    "analyse",
    "centre_of_pressure",
    "convex_hull",
    "ground_wrench",
    "polygon_signed_distance",
]

FOOT_BODIES: tuple[str, str] = ("left_ankle_roll_link", "right_ankle_roll_link")
"""Bodies carrying the sole colliders."""
_FOOT_BOX_GEOMS: tuple[str, str] = ("left_foot_box_collision", "right_foot_box_collision")


class DynamicsParams(BaseModel):
    """Parameters of the ``dynamics`` filter."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    margin_m: float = Field(default=0.02, ge=0.0, le=0.1)
    """How far inside the support polygon the CoP must stay, m (our choice: 2 cm, a third of the
    foot's 6 cm width — what the rectangular ``foot_box`` overstates at the heel against the
    trainer's capsule contacts, and room for a tracking error of the CoP)."""
    min_share: float = Field(default=0.9, ge=0.0, le=1.0)
    """Share of frames that must pass (our choice: 90 %; a tracking policy balances through an
    excursion of a tenth of the clip, 0.8 s of Punch's 8 s, but not a sustained one)."""
    contact_height_m: float = Field(default=SKATE_HEIGHT_M, gt=0.0, le=0.2)
    """A sole corner below this height supports the robot (``protos.metrics.SKATE_HEIGHT_M``: the
    5 cm foot-contact height of HumanML3D's features and the ``foot_slip`` filter)."""
    smoothing_s: float = Field(default=0.1, ge=0.0, le=1.0)
    """σ of the Gaussian smoothing of the velocities before differencing, s (our choice: 0.1 s, two
    frames at the prior's 20 fps; double differences of 20 fps positions turn a 5 mm jitter into
    2 m/s², a 14 cm CoP swing, and a balance controller does not follow changes faster than
    ~0.1 s). 0: no smoothing."""
    flight_force_share: float = Field(default=0.1, ge=0.0, le=1.0)
    """A frame with no sole on the floor passes when the wrench it needs is at most this share of
    the body weight, i.e. the motion is ballistic (our choice: 10 %)."""


@dataclass(frozen=True)
class DynamicsReport:
    """What the inverse dynamics of one clip found, per frame (T frames)."""

    force: np.ndarray
    """(T, 3) world force the ground must apply, N."""
    moment: np.ndarray
    """(T, 3) world moment of that wrench about the world origin, N·m."""
    cop: np.ndarray
    """(T, 2) centre of pressure on the floor, m (NaN where ``F_z ≤ 0``)."""
    grounded: np.ndarray
    """(T,) whether any sole corner is below ``contact_height_m``."""
    support_distance: np.ndarray
    """(T,) signed distance of the CoP to the support polygon, m, positive inside (NaN in flight or
    where ``F_z ≤ 0``)."""
    frame_ok: np.ndarray
    """(T,) whether each frame passes."""
    body_weight: float
    """m g of the model, N."""

    @property
    def share(self) -> float:
        """Share of frames that pass."""
        return float(np.mean(self.frame_ok))

    @property
    def worst_frame(self) -> int | None:
        """The frame whose CoP is furthest outside (least inside) the polygon; None if none has one."""
        d = self.support_distance
        if not np.isfinite(d).any():
            return None
        return int(np.nanargmin(d))


def centre_of_pressure(force: np.ndarray, moment: np.ndarray) -> np.ndarray:
    """Centre of pressure on the floor z = 0 of a ground wrench, (..., 2), m.

    Ground forces ``f_i`` act at floor points ``p_i = (x_i, y_i, 0)``, plus a free moment about z.
    About the world origin ``M = Σ p_i × f_i + τ_z e_z``, whose horizontal components are
    ``M_x = Σ y_i f_iz`` and ``M_y = −Σ x_i f_iz`` (the ``z_i = 0`` terms vanish). The CoP is the
    normal-force-weighted mean of the ``p_i``: ``x = Σ x_i f_iz / F_z = −M_y / F_z`` and
    ``y = Σ y_i f_iz / F_z = M_x / F_z``. Standing still, the ground carries the weight at the
    centre of mass ``c``: ``F = (0, 0, m g)``, ``M = c × F = (c_y m g, −c_x m g, 0)``, and the CoP is
    ``(c_x, c_y)``.

    Args:
        force: (..., 3) total ground force, N.
        moment: (..., 3) its moment about the world origin, N·m.

    Returns:
        (..., 2) CoP, m; NaN where ``F_z ≤ 0`` (the floor cannot pull).
    """
    force, moment = np.asarray(force, dtype=np.float64), np.asarray(moment, dtype=np.float64)
    fz = force[..., 2]
    safe = np.where(fz > 0.0, fz, np.nan)
    return np.stack([-moment[..., 1] / safe, moment[..., 0] / safe], axis=-1)


def convex_hull(points: np.ndarray) -> np.ndarray:
    """Convex hull of 2-D points, counter-clockwise, without collinear points (monotone chain).

    Args:
        points: (N, 2) points, N ≥ 1.

    Returns:
        (H, 2) hull vertices, CCW; H is 1 for coincident points and 2 for collinear ones.
    """
    pts = np.unique(np.asarray(points, dtype=np.float64).reshape(-1, 2), axis=0)  # sorted by x, y
    if len(pts) <= 2:
        return pts

    def cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
        return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))

    def chain(seq: np.ndarray) -> list[np.ndarray]:
        out: list[np.ndarray] = []
        for p in seq:
            while len(out) >= 2 and cross(out[-2], out[-1], p) <= 1e-12:
                out.pop()
            out.append(p)
        return out

    lower, upper = chain(pts), chain(pts[::-1])
    return np.array(lower[:-1] + upper[:-1])


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    denom = float(ab @ ab)
    s = 0.0 if denom == 0.0 else min(1.0, max(0.0, float((p - a) @ ab) / denom))
    return float(np.linalg.norm(p - (a + s * ab)))


def polygon_signed_distance(point: np.ndarray, hull: np.ndarray) -> float:
    """Signed distance of a 2-D point to a convex polygon, m: positive inside, negative outside.

    Args:
        point: (2,) the point.
        hull: (H, 2) CCW convex polygon (:func:`convex_hull`); a point or a segment (H ≤ 2) has no
            inside, so every point is at minus its distance to it.

    Returns:
        Inside: the distance to the nearest edge; outside: minus the distance to the boundary.
    """
    p, h = np.asarray(point, dtype=np.float64), np.asarray(hull, dtype=np.float64)
    if len(h) == 1:
        return -float(np.linalg.norm(p - h[0]))
    edges = [(h[i], h[(i + 1) % len(h)]) for i in range(len(h) if len(h) > 2 else 1)]
    boundary = min(_segment_distance(p, a, b) for a, b in edges)
    if len(h) == 2:
        return -boundary
    inside = all((b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]) >= 0.0 for a, b in edges)
    return boundary if inside else -boundary


@functools.cache
def _model() -> tuple[mujoco.MjModel, tuple[int, int], np.ndarray]:
    """The G1 without contacts or constraints, the foot body ids, and the (4, 3) sole corners."""
    import mujoco

    model = emb.load_model("mjx")
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT | mujoco.mjtDisableBit.mjDSBL_CONTACT
    jids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in emb.JOINT_NAMES]
    free = model.body_jntadr[1]
    if (
        model.nq != 7 + emb.NUM_JOINTS
        or model.jnt_type[free] != mujoco.mjtJoint.mjJNT_FREE
        or list(model.jnt_qposadr[jids]) != list(range(7, 7 + emb.NUM_JOINTS))
        or model.jnt_bodyid[free] != 1
        or np.any(model.jnt_pos[free] != 0.0)
    ):
        raise RuntimeError("G1 model: expected a free joint at the pelvis origin, then JOINT_NAMES in order")
    feet = tuple(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in FOOT_BODIES)
    gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, _FOOT_BOX_GEOMS[0])
    c, s = model.geom_pos[gid], model.geom_size[gid]
    corners = np.array(
        [[c[0] + sx * s[0], c[1] + sy * s[1], c[2] - s[2]] for sx in (-1, 1) for sy in (-1, 1)]
    )
    return model, (int(feet[0]), int(feet[1])), corners


def _gaussian_smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian filter along axis 0 with edge values repeated; ``sigma`` in samples (0: identity)."""
    if sigma <= 0.0 or len(x) < 2:
        return x
    r = max(1, math.ceil(3.0 * sigma))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    padded = np.concatenate([np.repeat(x[:1], r, 0), x, np.repeat(x[-1:], r, 0)])
    return np.stack([np.convolve(padded[:, j], k, mode="valid") for j in range(x.shape[1])], axis=1)


def ground_wrench(
    traj: RobotTrajectory, smoothing_s: float = 0.1
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ground wrench a trajectory needs, by ``mj_inverse`` on the contact-free G1.

    Args:
        traj: The clip (at least 3 frames).
        smoothing_s: σ of the Gaussian smoothing of the velocities, s (0: none).

    Returns:
        ``(force, moment, sole)``: (T, 3) world force, N; (T, 3) its world moment about the world
        origin, N·m; (T, 2 feet, 4 corners, 3) world positions of the sole corners, m.

    Raises:
        InvalidInput: fewer than 3 frames.
    """
    import mujoco

    T = traj.num_frames
    if T < 3:
        raise InvalidInput("trajectory.root_pos", f"inverse dynamics needs at least 3 frames, got {T}")
    model, feet, corners = _model()
    data = mujoco.MjData(model)
    qpos, fps = np.asarray(traj.qpos, dtype=np.float64), float(traj.fps)
    half = np.empty((T - 1, model.nv))
    for t in range(T - 1):
        mujoco.mj_differentiatePos(model, half[t], 1.0 / fps, qpos[t], qpos[t + 1])
    half = _gaussian_smooth(half, smoothing_s * fps)
    qvel = np.concatenate([half[:1], 0.5 * (half[1:] + half[:-1]), half[-1:]])
    inner = (half[1:] - half[:-1]) * fps
    qacc = np.concatenate([inner[:1], inner, inner[-1:]])
    force, moment = np.empty((T, 3)), np.empty((T, 3))
    sole = np.empty((T, 2, 4, 3))
    for t in range(T):
        data.qpos[:], data.qvel[:], data.qacc[:] = qpos[t], qvel[t], qacc[t]
        mujoco.mj_inverse(model, data)
        f, tau = data.qfrc_inverse[0:3], data.qfrc_inverse[3:6]
        R, p = data.xmat[1].reshape(3, 3), data.xpos[1]
        force[t] = f
        moment[t] = R @ tau + np.cross(p, f)
        for k, b in enumerate(feet):
            sole[t, k] = data.xpos[b] + corners @ data.xmat[b].reshape(3, 3).T
    return force, moment, sole


def analyse(traj: RobotTrajectory, params: DynamicsParams | None = None) -> DynamicsReport:
    """Per-frame CoP, support polygon distance and verdict of a clip (see the module docstring)."""
    p = params or DynamicsParams()
    force, moment, sole = ground_wrench(traj, p.smoothing_s)
    model, _, _ = _model()
    weight = float(model.body_subtreemass[1] * np.linalg.norm(model.opt.gravity))
    cop = centre_of_pressure(force, moment)
    T = traj.num_frames
    distance = np.full(T, np.nan)
    grounded = np.zeros(T, dtype=bool)
    ok = np.zeros(T, dtype=bool)
    for t in range(T):
        corners = sole[t].reshape(-1, 3)
        support = corners[corners[:, 2] < p.contact_height_m, :2]
        grounded[t] = len(support) > 0
        if not grounded[t]:
            ok[t] = bool(np.linalg.norm(force[t]) <= p.flight_force_share * weight)
        elif np.isfinite(cop[t]).all():
            distance[t] = polygon_signed_distance(cop[t], convex_hull(support))
            ok[t] = bool(distance[t] >= p.margin_m)
    return DynamicsReport(force, moment, cop, grounded, distance, ok, weight)
