"""Task post-optimisation of F_post trajectories (paper appendix, "Filtering Process & Optimization").

The joint trajectory that F_post recovered is refined before the filters run: it keeps tracking its
own 22 feature keypoints (the prior's motion) while task costs act on it — end-effector path
smoothness Σ‖x_t − x_{t+1}‖, SDF obstacle avoidance d(x, λ) against the scene's boxes, end-effector
position and orientation targets ψ, the inter-hand distance = box width, and foot-slip penalties
(foot velocity in contact, change of inter-foot distance). Joint limits are hard (projection), the
waist is locked in the 27-DoF mode, as in the shared solver.

``services.common.kinematics.solver`` has no hook for extra residuals, so this module holds a small
jitted projected-Adam loop of its own (written out in ``_optimize``) over the same variables
(q, root position, root rotation vector on a warm start) and the same pieces: the JAX G1 tree
(``kinematics.robot``), ``solver.so3_exp`` and the pure residuals of ``kinematics.costs``. Shapes
are fixed per (batch, bucket length), so each bucket compiles once; targets are dense (L, 22) arrays
with weights, obstacles are padded to ``MAX_OBSTACLES``.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace

import jax
import jax.numpy as jnp
import numpy as np

from protos import embodiment as emb
from protos.errors import InvalidInput
from protos.motion import FOOT_CONTACT_HEIGHT_M, FOOT_CONTACT_SPEED_MPS, MAX_FRAMES
from protos.rotations import mat_to_quat_np, quat_to_mat_np
from protos.tasks import TaskInstance
from protos.trajectory import RobotTrajectory
from services.common.kinematics import costs, optim
from services.common.kinematics.robot import KinematicTree, g1_tree
from services.common.kinematics.solver import so3_exp

__all__ = [
    "DISTANCE_PAIRS",
    "MAX_OBSTACLES",
    "SDF_FRAMES",
    "TASK_TERMS",
    "PostOptConfig",
    "PostOptResult",
    "PostOptWeights",
    "post_optimize",
]

SDF_FRAMES: tuple[str, ...] = (
    "right_wrist_yaw_link",
    "left_wrist_yaw_link",
    "right_palm",
    "left_palm",
    "right_elbow_link",
    "left_elbow_link",
)
"""Robot frames the obstacle cost can act on; a task picks a subset (``TaskTemplate.sdf_frames``)."""
DISTANCE_PAIRS: tuple[tuple[str, str], ...] = (("left_rubber_hand", "right_rubber_hand"),)
"""Frame pairs a ``protos.tasks.DistanceTarget`` may name (static, so the shapes never change)."""
MAX_OBSTACLES = 4
"""Obstacle boxes per scene the optimiser takes (padded); the eight tasks have at most one."""
TASK_TERMS: tuple[str, ...] = (
    "ee_step",
    "obstacle",
    "position",
    "orientation",
    "distance",
    "foot_slip",
    "foot_distance",
)
"""Cost terms that come from the task (the others keep the motion the prior made)."""

_FEATURE_FRAMES = tuple(f for _, f in emb.FEATURE_KEYPOINTS)
_WRISTS = ("left_wrist_yaw_link", "right_wrist_yaw_link")
_FEET = ("left_ankle_roll_link", "right_ankle_roll_link")


@dataclass(frozen=True)
class PostOptWeights:
    """Cost weights (traced: changing them does not recompile). Residuals are in m unless noted."""

    track: float = 1.0
    """Stay on the F_post trajectory's own 22 keypoints (keeps the generated motion)."""
    smooth_q: float = 0.3
    """Joint accelerations, rad per frame² (as the shared solver)."""
    smooth_root: float = 1.0
    """Root position and orientation accelerations."""
    ee_step: float = 0.3
    """Wrist path smoothness ‖x_t − x_{t+1}‖ (appendix, every manipulation task)."""
    obstacle: float = 30.0
    """SDF obstacle avoidance d(x, λ) of ``TaskTemplate.sdf_frames`` (appendix: Pick, Pour)."""
    goal: float = 20.0
    """Keypoints onto their ``goal`` targets (the wrist at contact; the squat pelvis)."""
    path: float = 10.0
    """Keypoints onto their ``path`` targets (drawer pull, wipe stroke)."""
    stance: float = 10.0
    """Feet onto their ``stance`` targets (``tasks.base.FeetStance``: a stationary stance)."""
    orientation: float = 1.0
    """End-effector orientation onto its targets ψ_des (side grasp, pouring, drawer handle)."""
    distance: float = 5.0
    """Inter-hand distance onto the box width (appendix: Deep Squat & Pick)."""
    foot_slip: float = 1.0
    """Horizontal sole motion while a foot is in contact."""
    foot_roll: float = 1.0
    """sin(roll) of a grounded sole (in contact, or lowest point below ``FOOT_CONTACT_HEIGHT_M``):
    a grounded foot stands on its sole, not on an edge (``costs.foot_roll``)."""
    foot_distance: float = 1.0
    """Change of the inter-foot distance (from frame 0) while both feet are in contact."""
    floor: float = 10.0
    """Sole points below the floor."""
    velocity: float = 0.02
    """Joint speed beyond 90 % of the URDF limits, rad/s."""


@dataclass(frozen=True)
class PostOptConfig:
    """Static optimiser settings (part of the compilation key, except ``sdf_margin_m``)."""

    iterations: int = 150
    """Projected-Adam steps."""
    lr_q: float = 0.02
    """Step size for joint angles, rad (the warm start is close: smaller than F_post's 0.05)."""
    lr_root_pos: float = 0.01
    """Step size for the root position, m."""
    lr_root_rot: float = 0.01
    """Step size for the root rotation vector, rad."""
    final_lr_fraction: float = 0.05
    """The step decays on a cosine to this fraction of its start."""
    lock_waist: bool = True
    """27-DoF mode: waist roll and pitch held at zero (paper §III-C, as F_post)."""
    limit_factor: float = emb.TARGET_SOFT_LIMIT_FACTOR
    """Joint angles stay within this centred fraction of each range: the gateway's soft limit, as
    F_post (a reference never holds a joint where the robot's commands are clamped)."""
    sdf_margin_m: float = 0.04
    """λ of d(x, λ): the obstacle cost is zero beyond it; 1 cm above the filters' β = 0.03 m."""
    buckets: tuple[int, ...] = (64, 128, MAX_FRAMES)
    """Padded lengths (one compilation each)."""
    batch_size: int = 1
    """Clips optimised together (the batch is padded to it)."""


@dataclass(frozen=True)
class PostOptResult:
    """One refined clip."""

    trajectory: RobotTrajectory
    """The refined trajectory (hand schedule and task instance in ``meta["task"]`` attached)."""
    cost_before: dict[str, float]
    """Each cost's summed squared residual per frame (weights applied) on the input."""
    cost_after: dict[str, float]
    """The same on the output."""


@dataclass(frozen=True)
class _Static:
    iterations: int
    lr_q: float
    lr_root_pos: float
    lr_root_rot: float
    final_lr_fraction: float
    lock_waist: bool
    limit_factor: float


def _sole_offsets() -> np.ndarray:
    return np.array([emb.FOOT_SOLE_POINTS["heel"], emb.FOOT_SOLE_POINTS["toe"]])


def _edge_offsets() -> np.ndarray:
    return np.array([emb.FOOT_EDGE_POINTS["plus_y"], emb.FOOT_EDGE_POINTS["minus_y"]])


def _terms(v: dict, a: dict, w: dict, tree: KinematicTree, margin: jax.Array) -> dict[str, jax.Array]:
    """Every residual at variables ``v`` given the problem arrays ``a`` (``_arrays``)."""
    root_rot = a["root_rot0"] @ so3_exp(v["root_rotvec"])
    pos, rot = jax.vmap(jax.vmap(tree.forward_kinematics_mat))(v["root_pos"], root_rot, v["q"])
    kp = tree.frame_indices(list(_FEATURE_FRAMES))
    mask = a["mask"]
    B, L = mask.shape
    foot_idx = tree.frame_indices(list(_FEET))
    feet = pos[:, :, foot_idx, None, :] + jnp.einsum(
        "blfij,pj->blfpi", rot[:, :, foot_idx], jnp.asarray(_sole_offsets(), pos.dtype)
    )
    edges = pos[:, :, foot_idx, None, :] + jnp.einsum(
        "blfij,pj->blfpi", rot[:, :, foot_idx], jnp.asarray(_edge_offsets(), pos.dtype)
    )
    grounded = costs.grounded_gate(feet, a["ref_contact"], FOOT_CONTACT_HEIGHT_M)
    wrists = pos[:, :, tree.frame_indices(list(_WRISTS))].reshape(B, L, -1)
    sdf_pts = pos[:, :, tree.frame_indices(list(SDF_FRAMES))]
    pa = pos[:, :, tree.frame_indices([p for p, _ in DISTANCE_PAIRS])]
    pb = pos[:, :, tree.frame_indices([q for _, q in DISTANCE_PAIRS])]
    ankles = pos[:, :, tree.frame_indices(list(_FEET))]
    both = a["ref_contact"][..., 0] * a["ref_contact"][..., 1] * mask
    d_feet = jnp.broadcast_to(a["ref_foot_distance"][:, None, None], (B, L, 1))
    return {
        "track": costs.absolute_position(
            pos[:, :, kp], a["ref_keypoints"], jnp.ones((B, len(kp))), mask, w["track"]
        ),
        "smooth_q": costs.smoothness(v["q"], mask, w["smooth_q"]),
        "smooth_root": costs.smoothness(
            jnp.concatenate([v["root_pos"], root_rot.reshape(B, L, 9)], -1), mask, w["smooth_root"]
        ),
        "ee_step": costs.first_difference(wrists, mask, w["ee_step"]),
        "obstacle": costs.obstacle_clearance(
            sdf_pts,
            a["box_center"],
            a["box_rot"],
            a["box_half"],
            a["box_active"],
            a["sdf_weight"],
            margin,
            mask,
            w["obstacle"],
        ),
        "position": costs.point_target(pos[:, :, kp], a["pos_target"], a["pos_weight"], 1.0),
        "orientation": costs.rotation_target(
            rot[:, :, kp], a["rot_target"], a["rot_weight"], w["orientation"]
        ),
        "distance": costs.pair_distance(pa, pb, a["pair_target"], a["pair_weight"], w["distance"]),
        "foot_slip": costs.foot_slip(feet, a["ref_contact"], mask, w["foot_slip"]),
        "foot_distance": costs.pair_distance(
            ankles[:, :, :1], ankles[:, :, 1:], d_feet, both[..., None], w["foot_distance"]
        ),
        "foot_roll": costs.foot_roll(edges, grounded, mask, w["foot_roll"]),
        "floor": costs.floor_penetration(
            jnp.concatenate([feet, edges], 3).reshape(B, L, -1, 3), mask, w["floor"]
        ),
        "velocity": costs.joint_velocity_limit(v["q"], a["vel_limit"], a["fps"], mask, w["velocity"]),
    }


@functools.partial(jax.jit, static_argnames=("static",))
def _optimize(a: dict, w: dict, margin: jax.Array, tree: KinematicTree, static: _Static) -> tuple:
    """Projected Adam over ``iterations`` steps; one extra step only measures the result.

    The whole program holds one FK graph (inside the scan), so it compiles in about the time the
    FK's gradient takes; the reference (keypoints, contacts) comes in as data.
    """
    lower, upper, lock = optim.joint_box(static.lock_waist, a["q0"].dtype, static.limit_factor)
    frames = jnp.maximum(jnp.sum(a["mask"]), 1.0)
    per_clip = jnp.maximum(jnp.sum(a["mask"], axis=1), 1.0)

    def project(v: dict) -> dict:
        return {**v, "q": optim.project_joints(v["q"], lower, upper, lock)}

    def loss_fn(v: dict) -> tuple[jax.Array, dict[str, jax.Array]]:
        terms = _terms(v, a, w, tree, margin)
        per = {k: jnp.sum(r * r, axis=tuple(range(1, r.ndim))) / per_clip for k, r in terms.items()}
        return sum(jnp.sum(r * r) for r in terms.values()) / frames, per  # type: ignore[return-value]

    lrs = {"q": static.lr_q, "root_pos": static.lr_root_pos, "root_rotvec": static.lr_root_rot}
    n = static.iterations
    v0 = {"q": a["q0"], "root_pos": a["root_pos0"], "root_rotvec": jnp.zeros_like(a["root_pos0"])}
    schedule = optim.AdamSchedule(n, static.final_lr_fraction, measure_final=True)
    final, losses, per = optim.projected_adam(loss_fn, v0, lrs, project, schedule)
    root_rot = a["root_rot0"] @ so3_exp(final["root_rotvec"])
    before = {k: x[0] for k, x in per.items()}
    after = {k: x[n] for k, x in per.items()}
    return final["q"], final["root_pos"], root_rot, before, after, losses[:n]


def _reference(traj: RobotTrajectory) -> dict[str, np.ndarray]:
    """What the input fixes (MuJoCo FK, no compilation): keypoints, foot contacts, foot distance.

    A foot is in contact where its lowest sole point is below ``FOOT_CONTACT_HEIGHT_M`` and its
    sole points move slower than ``FOOT_CONTACT_SPEED_MPS`` (the feature encoder's rule).
    """
    # Imported here: the tasks package imports this module (for PostOptWeights).
    from services.common.kinematics.keypoints import frame_poses
    from services.prior.tasks.geometry import sole_points

    t = traj
    keypoints, _ = frame_poses(_FEATURE_FRAMES, t.root_pos, t.root_quat, t.joint_pos, engine="mujoco")
    sole = sole_points(t.root_pos, t.root_quat, t.joint_pos)  # (T, 2, 2, 3)
    low = sole[..., 2].min(-1) < FOOT_CONTACT_HEIGHT_M
    speed = np.linalg.norm(np.diff(sole[..., :2], axis=0), axis=-1).max(-1) * t.fps
    slow = np.concatenate([speed, speed[-1:]], axis=0) < FOOT_CONTACT_SPEED_MPS if len(speed) else low
    ankles, _ = frame_poses(_FEET, t.root_pos[:1], t.root_quat[:1], t.joint_pos[:1], engine="mujoco")
    return {
        "ref_keypoints": keypoints,
        "ref_contact": (low & slow).astype(np.float64),
        "ref_foot_distance": np.array(np.linalg.norm(ankles[0, 0] - ankles[0, 1])),
    }


def _pad(x: np.ndarray, L: int) -> np.ndarray:
    return np.concatenate([x, np.repeat(x[-1:], L - len(x), axis=0)]) if len(x) < L else x


def _arrays(
    traj: RobotTrajectory, inst: TaskInstance, weights: PostOptWeights, sdf_frames: tuple[str, ...], L: int
) -> dict[str, np.ndarray]:
    """Dense problem arrays of one clip, padded to L frames (module doc)."""
    T = traj.num_frames
    names = emb.FEATURE_KEYPOINT_NAMES
    pos_t = np.zeros((L, 22, 3))
    pos_w = np.zeros((L, 22))
    for tgt in inst.targets:
        if tgt.role == "shaping":
            continue
        k = names.index(tgt.keypoint)
        pos_t[list(tgt.frames), k] = tgt.positions()
        role_weight = {"goal": weights.goal, "path": weights.path, "stance": weights.stance}
        pos_w[list(tgt.frames), k] = role_weight[tgt.role]
    rot_t = np.tile(np.eye(3), (L, 22, 1, 1))
    rot_w = np.zeros((L, 22))
    for o in inst.orientations:
        k = names.index(o.keypoint)
        rot_t[list(o.frames), k] = o.rotations()
        rot_w[list(o.frames), k] = 1.0
    pair_t = np.ones((L, len(DISTANCE_PAIRS)))
    pair_w = np.zeros((L, len(DISTANCE_PAIRS)))
    for i, d in enumerate(inst.distances):
        key = (d.frame_a, d.frame_b)
        pairs = [*DISTANCE_PAIRS, *((b, a) for a, b in DISTANCE_PAIRS)]
        if key not in pairs:
            raise InvalidInput(f"distances.{i}", f"pair {key} is not one of {DISTANCE_PAIRS}")
        j = pairs.index(key) % len(DISTANCE_PAIRS)
        pair_t[list(d.frames), j] = d.distance_m
        pair_w[list(d.frames), j] = 1.0
    obstacles = inst.scene.obstacles()
    if len(obstacles) > MAX_OBSTACLES:
        raise InvalidInput("scene.objects", f"at most {MAX_OBSTACLES} obstacles, got {len(obstacles)}")
    center = np.zeros((MAX_OBSTACLES, 3))
    rot = np.tile(np.eye(3), (MAX_OBSTACLES, 1, 1))
    half = np.full((MAX_OBSTACLES, 3), 0.01)
    active = np.zeros(MAX_OBSTACLES)
    for i, box in enumerate(obstacles):
        center[i], rot[i], half[i], active[i] = box.pos, box.rotation, box.half_extents, 1.0
    unknown = set(sdf_frames) - set(SDF_FRAMES)
    if unknown:
        raise InvalidInput("sdf_frames", f"unknown frames {sorted(unknown)}; choose from {SDF_FRAMES}")
    mask = np.zeros(L)
    mask[:T] = 1.0
    pos_w[T:] = rot_w[T:] = pair_w[T:] = 0.0
    ref = _reference(traj)
    contact = ref["ref_contact"].copy()
    for tgt in inst.targets:  # a held stance is a foot in contact on every held frame
        if tgt.role == "stance" and tgt.keypoint in ("left_foot", "right_foot"):
            contact[[f for f in tgt.frames if f < T], ("left_foot", "right_foot").index(tgt.keypoint)] = 1.0
    return {
        "ref_keypoints": _pad(ref["ref_keypoints"], L),
        "ref_contact": _pad(contact, L),
        "ref_foot_distance": ref["ref_foot_distance"],
        "q0": _pad(traj.joint_pos, L),
        "root_pos0": _pad(traj.root_pos, L),
        "root_rot0": _pad(quat_to_mat_np(traj.root_quat), L),
        "mask": mask,
        "pos_target": pos_t,
        "pos_weight": pos_w,
        "rot_target": rot_t,
        "rot_weight": rot_w,
        "pair_target": pair_t,
        "pair_weight": pair_w,
        "box_center": center,
        "box_rot": rot,
        "box_half": half,
        "box_active": active,
        "sdf_weight": np.array([1.0 if f in sdf_frames else 0.0 for f in SDF_FRAMES]),
    }


def post_optimize(
    trajectories: Sequence[RobotTrajectory],
    instances: Sequence[TaskInstance],
    weights: PostOptWeights | Sequence[PostOptWeights] | None = None,
    sdf_frames: tuple[str, ...] | Sequence[tuple[str, ...]] = (),
    config: PostOptConfig | None = None,
) -> list[PostOptResult]:
    """Refine F_post trajectories with their tasks' costs.

    Args:
        trajectories: (B,) clips in their start frame at ``instance.fps``, ``instance.num_frames`` long.
        instances: (B,) the task instance each clip was sampled for.
        weights: One set for all clips or one per clip; ``PostOptWeights()`` by default.
        sdf_frames: Frames kept clear of obstacles (subset of ``SDF_FRAMES``), for all or per clip.
        config: Optimiser settings.

    Returns:
        One result per clip: the refined trajectory (the instance's hand schedule and text, meta
        ``task`` = the instance, ``post_optimize`` = costs before/after) and the costs.

    Raises:
        InvalidInput: lengths, frame rates or targets do not fit.
    """
    cfg = config or PostOptConfig()
    B = len(trajectories)
    if len(instances) != B:
        raise InvalidInput("instances", f"expected {B} (one per trajectory), got {len(instances)}")
    ws = list(weights) if isinstance(weights, Sequence) else [weights or PostOptWeights()] * B
    frames_list: list[tuple[str, ...]]
    if sdf_frames and not isinstance(sdf_frames[0], str):
        frames_list = [tuple(str(n) for n in f) for f in sdf_frames]
    else:
        frames_list = [tuple(str(n) for n in sdf_frames)] * B
    if len(ws) != B or len(frames_list) != B:
        raise InvalidInput("weights", f"give one set of weights and sdf_frames, or {B} (one per trajectory)")
    for i, (traj, inst) in enumerate(zip(trajectories, instances, strict=True)):
        if traj.num_frames != inst.num_frames or abs(traj.fps - inst.fps) > 1e-9:
            raise InvalidInput(
                f"trajectories.{i}",
                f"{traj.num_frames} frames at {traj.fps:g} fps; the task instance has "
                f"{inst.num_frames} at {inst.fps:g}",
            )
    static = _Static(
        cfg.iterations,
        cfg.lr_q,
        cfg.lr_root_pos,
        cfg.lr_root_rot,
        cfg.final_lr_fraction,
        cfg.lock_waist,
        cfg.limit_factor,
    )
    g = emb.g1()
    results: list[PostOptResult] = []
    for start in range(0, B, cfg.batch_size):
        rows = list(range(start, min(B, start + cfg.batch_size)))
        T_max = max(trajectories[r].num_frames for r in rows)
        fitting = [b for b in cfg.buckets if b >= T_max]
        if not fitting:
            raise InvalidInput("trajectories", f"{T_max} frames exceed the largest bucket {max(cfg.buckets)}")
        L = min(fitting)
        per = [
            _arrays(trajectories[r], instances[r], ws[r], frames_list[r], L)
            for r in rows + [rows[0]] * (cfg.batch_size - len(rows))
        ]
        batch = {k: jnp.asarray(np.stack([p[k] for p in per]), jnp.float32) for k in per[0]}
        for i in range(len(rows), cfg.batch_size):
            batch["mask"] = batch["mask"].at[i].set(0.0)
        batch["vel_limit"] = jnp.asarray(g.vel_limit, jnp.float32)
        batch["fps"] = jnp.asarray(trajectories[rows[0]].fps, jnp.float32)
        w = {k: jnp.asarray(v, jnp.float32) for k, v in asdict(ws[rows[0]]).items()}
        if any(ws[r] != ws[rows[0]] for r in rows):
            raise InvalidInput("weights", "clips optimised in one batch must share their weights")
        q, root_pos, root_rot, before, after, _ = _optimize(
            batch, w, jnp.asarray(cfg.sdf_margin_m, jnp.float32), g1_tree(), static
        )
        q = np.clip(np.asarray(q, np.float64), *g.soft_bounds(cfg.limit_factor))
        root_pos, root_rot = np.asarray(root_pos, np.float64), np.asarray(root_rot, np.float64)
        for i, r in enumerate(rows):
            T, inst, src = trajectories[r].num_frames, instances[r], trajectories[r]
            cb = {k: float(v[i]) for k, v in before.items()}
            ca = {k: float(v[i]) for k, v in after.items()}
            meta = {
                **dict(src.meta),
                "task": inst.model_dump(mode="json"),
                "post_optimize": {"before": cb, "after": ca},
            }
            out = replace(
                src,
                root_pos=root_pos[i, :T],
                root_quat=mat_to_quat_np(root_rot[i, :T]),
                joint_pos=q[i, :T],
                hand_state=inst.hands.to_array(T),
                text=src.text or inst.text,
                meta=meta,
            )
            results.append(PostOptResult(out, cb, ca))
    return results
