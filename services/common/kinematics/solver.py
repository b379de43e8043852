"""The one trajectory optimiser: G1 joint angles + root SE(3) (+ a scale) tracking keypoint targets.

Used by retargeting (targets = human joints, scale optimised) and by the prior's F_post (targets =
decoded feature keypoints, scale fixed at 1). Whole trajectories are solved at once: B clips × L
frames, padded to fixed bucket shapes so that ``solve`` compiles once per (B, L, K) and options.

Variables per clip: ``q`` (L, 29) joint angles, ``root_pos`` (L, 3), ``root_rotvec`` (L, 3) — a
rotation vector applied on top of the warm-start root orientation ``root_rot0`` — and
``log_scale`` (1,). Joint position limits are hard: every step is projected onto the limit box,
so outputs have zero violations. The 27-DoF mode holds waist roll and pitch at zero.
The loop is the shared projected Adam with a cosine-decayed step (``kinematics.optim``). Optionally
(``SolverOptions.warmup_steps``) it starts from a per-frame Gauss-Newton solve of the per-frame
costs (absolute keypoints, posture, floor, contact height, foot roll) with hard limits by an active set, so
that Adam only has to add what couples frames (foot slip, smoothness, speed limits).
Keypoints and sole points come from ``point_fk`` (analytic gradient and Jacobian).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field, replace

import jax
import jax.numpy as jnp
import jax.scipy.linalg
import numpy as np

from protos import embodiment
from protos.motion import FOOT_CONTACT_HEIGHT_M
from protos.rotations import rot_z_np
from services.common.kinematics import costs, optim
from services.common.kinematics.point_fk import point_jacobian, point_positions
from services.common.kinematics.robot import KinematicTree, g1_tree

__all__ = [
    "SolverOptions",
    "TrackingProblem",
    "TrackingVars",
    "TrackingWeights",
    "so3_exp",
    "solve",
    "solve_tracking",
    "trace_count",
]

_TRACES = {"solve": 0}


def trace_count() -> int:
    """How many times ``solve`` has been traced (compiled) in this process; tests use it."""
    return _TRACES["solve"]


def so3_exp(w: jax.Array) -> jax.Array:
    """Rotation matrices from rotation vectors, (..., 3) -> (..., 3, 3); smooth at zero."""
    theta2 = jnp.sum(w * w, axis=-1)[..., None, None]
    theta = jnp.sqrt(theta2 + 1e-12)
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    zero = jnp.zeros_like(x)
    K = jnp.stack(
        [jnp.stack([zero, -z, y], -1), jnp.stack([z, zero, -x], -1), jnp.stack([-y, x, zero], -1)], -2
    )
    a = jnp.sin(theta) / theta
    b = (1.0 - jnp.cos(theta)) / (theta2 + 1e-12)
    b = jnp.where(theta2 < 1e-8, 0.5 - theta2 / 24.0, b)
    return jnp.eye(3, dtype=w.dtype) + a * K + b * (K @ K)


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=list(
        (
            "absolute",
            "relative",
            "direction",
            "foot_slip",
            "ground_slip",
            "contact_height",
            "foot_roll",
            "floor",
            "smooth_q",
            "smooth_root",
            "velocity",
            "posture",
            "scale",
        )
    ),
    meta_fields=[],
)
@dataclass(frozen=True)
class TrackingWeights:
    """Cost weights (traced: changing them does not recompile). Defaults suit retargeting at 30 fps."""

    absolute: float = 1.0
    """Scaled absolute keypoint positions."""
    relative: float = 1.0
    """Vectors between kinematic-chain neighbours."""
    direction: float = 0.2
    """Unit directions between neighbours (relative joint angles)."""
    foot_slip: float = 3.0
    """Horizontal foot motion while the source foot is in contact."""
    ground_slip: float = 0.0
    """Sole points near the floor sliding faster than ``SolverOptions.ground_slip_speed_mps``,
    whatever the source contacts (``costs.ground_slip``); 0 leaves it out."""
    contact_height: float = 1.0
    """Feet in contact rest on the floor."""
    foot_roll: float = 0.5
    """Grounded feet stand on their soles, not on an edge: sin(roll) of each sole in contact or
    with its lowest point below ``protos.motion.FOOT_CONTACT_HEIGHT_M`` (``costs.foot_roll``)."""
    floor: float = 10.0
    """Sole points below the floor."""
    smooth_q: float = 0.3
    """Joint accelerations (per frame²)."""
    smooth_root: float = 1.0
    """Root position and orientation accelerations."""
    velocity: float = 0.02
    """Joint speed beyond 90 % of the URDF limits (rad/s)."""
    posture: float = 0.03
    """Pull towards the nominal pose (redundant joints)."""
    scale: float = 3.0
    """Keep the scale near its initial estimate (log space)."""


@dataclass(frozen=True)
class SolverOptions:
    """Static solver settings (part of the compilation key)."""

    iterations: int = 250
    """Projected-Adam steps over the whole batch."""
    lr_q: float = 0.04
    """Step size for joint angles, rad."""
    lr_root_pos: float = 0.02
    """Step size for the root position, m."""
    lr_root_rot: float = 0.03
    """Step size for the root rotation vector, rad."""
    lr_scale: float = 0.01
    """Step size for the log scale."""
    final_lr_fraction: float = 0.05
    """The step decays on a cosine to this fraction of its start."""
    lock_waist: bool = True
    """27-DoF mode: waist roll and pitch held at zero (paper §III-C)."""
    limit_factor: float = 1.0
    """Joint angles stay within this centred fraction of each joint's range: 1.0 (the MJCF limits)
    for retargeting; the prior's F_post uses the gateway's soft limit, so that a reference never
    holds a joint where the robot cannot be sent."""
    optimise_scale: bool = True
    """Optimise the link-length scale (retargeting); False keeps ``log_scale0`` (F_post)."""
    warmup_steps: int = 0
    """Per-frame Gauss-Newton steps before Adam (0: start Adam from ``init`` as given)."""
    warmup_damping: float = 1e-3
    """Levenberg-Marquardt damping of the warm-up steps (added to every diagonal entry)."""
    robust_delta_m: float = 0.0
    """> 0: absolute keypoint distances use a pseudo-Huber loss with this transition, m
    (``costs.robust_factor``); 0: squared distances."""
    ground_slip_height_m: float = 0.06
    """Height below which a sole point counts as grounded for ``TrackingWeights.ground_slip``, m."""
    ground_slip_speed_mps: float = 0.4
    """Horizontal sole-point speed allowed near the floor, m/s."""


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=[
        "target",
        "keypoint_weight",
        "mask",
        "contact",
        "log_scale0",
        "scale_index",
        "root_rot0",
        "q_nominal",
        "fps",
    ],
    meta_fields=["frames", "pairs"],
)
@dataclass(frozen=True)
class TrackingProblem:
    """What to track for B clips of L (padded) frames.

    Attributes:
        target: (B, L, K, 3) target positions, unscaled, world frame (z up, floor z = 0), m.
        keypoint_weight: (B, K) per-keypoint weights, or (B, L, K) per frame and keypoint.
        mask: (B, L) 1 for real frames, 0 for padding.
        contact: (B, L, 2) source foot contacts (left, right), 0/1.
        log_scale0: (S,) initial (or fixed) log scales; targets of clip b are multiplied by
            exp(log_scale[scale_index[b]]), so windows of one source clip can share one scale.
        scale_index: (B,) int, which scale each row uses.
        root_rot0: (B, L, 3, 3) warm-start root orientations.
        q_nominal: (29,) nominal pose for the posture cost.
        fps: frame rate, Hz (velocity limits).
        frames: (K,) robot frame names that track the targets (static).
        pairs: (parent, child) keypoint index pairs for the relative costs (static).
    """

    target: jax.Array
    keypoint_weight: jax.Array
    mask: jax.Array
    contact: jax.Array
    log_scale0: jax.Array
    scale_index: jax.Array
    root_rot0: jax.Array
    q_nominal: jax.Array
    fps: jax.Array
    frames: tuple[str, ...] = field(default=())
    pairs: tuple[tuple[int, int], ...] = field(default=())


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["q", "root_pos", "root_rotvec", "log_scale"],
    meta_fields=[],
)
@dataclass(frozen=True)
class TrackingVars:
    """Optimisation variables: q (B, L, 29), root_pos (B, L, 3), root_rotvec (B, L, 3), log_scale (S,)."""

    q: jax.Array
    root_pos: jax.Array
    root_rotvec: jax.Array
    log_scale: jax.Array


_EDGE_WIDTH_M = float(
    np.linalg.norm(np.subtract(embodiment.FOOT_EDGE_POINTS["plus_y"], embodiment.FOOT_EDGE_POINTS["minus_y"]))
)
"""Distance between a sole's two edge points, m."""


def _sole_offsets() -> np.ndarray:
    return np.array([embodiment.FOOT_SOLE_POINTS["heel"], embodiment.FOOT_SOLE_POINTS["toe"]])


def _edge_offsets() -> np.ndarray:
    return np.array([embodiment.FOOT_EDGE_POINTS["plus_y"], embodiment.FOOT_EDGE_POINTS["minus_y"]])


def _points(frames: tuple[str, ...]) -> tuple[tuple[str, tuple[float, float, float]], ...]:
    """The tracked frames, then the soles' points of the left and right foot.

    Heel and toe (``FOOT_SOLE_POINTS``) of each foot, then the +y and -y edges of each
    (``FOOT_EDGE_POINTS``).
    """
    sole = [
        (f"{side}_ankle_roll_link", (float(off[0]), float(off[1]), float(off[2])))
        for offsets in (_sole_offsets(), _edge_offsets())
        for side in ("left", "right")
        for off in offsets
    ]
    return (*((f, (0.0, 0.0, 0.0)) for f in frames), *sole)


def _loss_terms(
    v: TrackingVars,
    p: TrackingProblem,
    w: TrackingWeights,
    tree: KinematicTree,
    vel_limit: jax.Array,
    options: SolverOptions | None = None,
) -> dict[str, jax.Array]:
    options = options or SolverOptions()
    root_rot = p.root_rot0 @ so3_exp(v.root_rotvec)
    B, L = p.mask.shape
    K = len(p.frames)
    flat = point_positions(
        tree,
        _points(p.frames),
        v.root_pos.reshape(B * L, 3),
        root_rot.reshape(B * L, 3, 3),
        v.q.reshape(B * L, -1),
    ).reshape(B, L, K + 8, 3)
    robot = flat[:, :, :K]
    feet = flat[:, :, K : K + 4].reshape(B, L, 2, 2, 3)
    edges = flat[:, :, K + 4 :].reshape(B, L, 2, 2, 3)
    grounded = costs.grounded_gate(feet, p.contact, FOOT_CONTACT_HEIGHT_M)
    target = p.target * jnp.exp(v.log_scale)[p.scale_index][:, None, None, None]
    rot_flat = root_rot.reshape(B, L, 9)
    return {
        "absolute": costs.absolute_position(
            robot, target, p.keypoint_weight, p.mask, w.absolute, options.robust_delta_m
        ),
        "relative": costs.relative_position(robot, target, p.pairs, p.mask, w.relative),
        "direction": costs.relative_direction(robot, target, p.pairs, p.mask, w.direction),
        "foot_slip": costs.foot_slip(feet, p.contact, p.mask, w.foot_slip),
        "ground_slip": costs.ground_slip(
            feet, p.mask, p.fps, w.ground_slip, options.ground_slip_height_m, options.ground_slip_speed_mps
        ),
        "contact_height": costs.contact_foot_height(feet, p.contact, p.mask, w.contact_height),
        "foot_roll": costs.foot_roll(edges, grounded, p.mask, w.foot_roll),
        "floor": costs.floor_penetration(flat[:, :, K:], p.mask, w.floor),
        "smooth_q": costs.smoothness(v.q, p.mask, w.smooth_q),
        "smooth_root": costs.smoothness(jnp.concatenate([v.root_pos, rot_flat], -1), p.mask, w.smooth_root),
        "velocity": costs.joint_velocity_limit(v.q, vel_limit, p.fps, p.mask, w.velocity),
        "posture": costs.posture(v.q, p.q_nominal, jnp.ones_like(p.q_nominal), p.mask, w.posture),
        "scale": costs.scale_prior(v.log_scale, p.log_scale0, w.scale),
    }


def _project(v: TrackingVars, lower: jax.Array, upper: jax.Array, lock: jax.Array) -> TrackingVars:
    return replace(v, q=optim.project_joints(v.q, lower, upper, lock))


def _warm_start(
    v: TrackingVars,
    p: TrackingProblem,
    w: TrackingWeights,
    tree: KinematicTree,
    options: SolverOptions,
    lower: jax.Array,
    upper: jax.Array,
    lock: jax.Array,
) -> TrackingVars:
    """Per-frame Gauss-Newton on the costs that do not couple frames (the GMR-style IK problem).

    Residuals per frame: absolute keypoints (pseudo-Huber weights re-evaluated each step when
    ``robust_delta_m`` > 0), posture, floor penetration and contact height of the sole points, with
    the same weights as the Adam loss. Each step solves ``(JᵀJ + λI) Δ = Jᵀr`` for the root
    translation, a body-frame root rotation and the joints; joints at a limit whose gradient points
    outward are held (active set), then the step is projected. The rotation step is added to
    ``root_rotvec`` (first order in the rotation vector). The scale stays at ``v.log_scale``.
    """
    B, L = p.mask.shape
    N, K, V = B * L, len(p.frames), 6 + v.q.shape[-1]
    dt = v.q.dtype
    points = _points(p.frames)
    scale = jnp.exp(v.log_scale)[p.scale_index]
    target = (p.target * scale[:, None, None, None]).reshape(N, K, 3)
    mask = p.mask.reshape(N)
    kw3 = p.keypoint_weight[:, None] if p.keypoint_weight.ndim == 2 else p.keypoint_weight
    kw = jnp.broadcast_to(kw3, (B, L, K)).reshape(N, K) * (w.absolute * mask)[:, None]
    contact_w = p.contact.reshape(N, 2) * (w.contact_height * mask)[:, None]
    floor_w = (w.floor * mask)[:, None]
    posture2 = jnp.broadcast_to(((w.posture * mask) ** 2)[:, None], (N, V - 6)) * lock
    diag = jnp.concatenate([jnp.zeros((N, 6), dt), posture2], 1) + options.warmup_damping
    R0 = p.root_rot0.reshape(N, 3, 3)
    jac_t = jnp.broadcast_to(jnp.eye(3, dtype=dt), (N, K + 8, 3, 3))

    def step(
        _: jax.Array, c: tuple[jax.Array, jax.Array, jax.Array]
    ) -> tuple[jax.Array, jax.Array, jax.Array]:
        root_pos, rotvec, q = c
        R = R0 @ so3_exp(rotvec)
        pos, jac_q = point_jacobian(tree, points, root_pos, R, q)
        # ∂p_k/∂δ_i = (R e_i) × (p_k − root_pos), laid out (N, P, 3 [component], 3 [i]).
        jac_r = jnp.swapaxes(
            jnp.cross(jnp.swapaxes(R, -1, -2)[:, None], (pos - root_pos[:, None])[:, :, None]), -1, -2
        )
        J = jnp.concatenate([jac_t, jac_r, jac_q * lock], -1)  # (N, K + 8, 3, V)
        err = pos[:, :K] - target
        wk = kw
        if options.robust_delta_m > 0:
            wk = wk * costs.robust_factor(jnp.sqrt(jnp.sum(err * err, -1) + 1e-12), options.robust_delta_m)
        all_z, J_all = pos[:, K:, 2], J[:, K:, 2]
        fw = floor_w * (all_z < 0)
        sole_z, J_z = pos[:, K : K + 4, 2].reshape(N, 2, 2), J[:, K : K + 4, 2].reshape(N, 2, 2, V)
        low = jnp.argmin(sole_z, -1)[..., None]
        z_low = jnp.take_along_axis(sole_z, low, -1)[..., 0]
        J_low = jnp.take_along_axis(J_z, low[..., None], 2)[:, :, 0]
        # Foot roll, linearised as (z₊ − z₋) / width (the edges' distance is fixed by the foot).
        edge_z, J_e = pos[:, K + 4 :, 2].reshape(N, 2, 2), J[:, K + 4 :, 2].reshape(N, 2, 2, V)
        grounded = costs.grounded_gate(
            pos[:, K : K + 4].reshape(1, N, 2, 2, 3), p.contact.reshape(1, N, 2), FOOT_CONTACT_HEIGHT_M
        )[0]
        roll_w = grounded * (w.foot_roll * mask)[:, None] / _EDGE_WIDTH_M
        r = jnp.concatenate(
            [
                (err * wk[..., None]).reshape(N, 3 * K),
                fw * all_z,
                contact_w * z_low,
                roll_w * (edge_z[..., 0] - edge_z[..., 1]),
            ],
            1,
        )
        Jr = jnp.concatenate(
            [
                (J[:, :K] * wk[..., None, None]).reshape(N, 3 * K, V),
                fw[..., None] * J_all,
                contact_w[..., None] * J_low,
                roll_w[..., None] * (J_e[:, :, 0] - J_e[:, :, 1]),
            ],
            1,
        )
        g = jnp.einsum("nrv,nr->nv", Jr, r)
        g = g.at[:, 6:].add(posture2 * (q - p.q_nominal))
        held = ((q <= lower + 1e-6) & (g[:, 6:] > 0)) | ((q >= upper - 1e-6) & (g[:, 6:] < 0)) | (lock == 0)
        free = jnp.concatenate([jnp.ones((N, 6), dt), 1.0 - held.astype(dt)], 1)
        H = jnp.einsum("nrv,nrw->nvw", Jr * free[:, None], Jr * free[:, None])
        H = H + jax.vmap(jnp.diag)(diag)
        # H is SPD: JᵀJ plus posture plus damping on every diagonal entry.
        delta = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(H), (g * free)[..., None])[..., 0]
        return (
            root_pos - delta[:, :3],
            rotvec - delta[:, 3:6],
            jnp.clip(q - delta[:, 6:], lower, upper) * lock,
        )

    c0 = (v.root_pos.reshape(N, 3), v.root_rotvec.reshape(N, 3), v.q.reshape(N, -1))
    root_pos, rotvec, q = jax.lax.fori_loop(0, options.warmup_steps, step, c0)
    return replace(
        v, root_pos=root_pos.reshape(B, L, 3), root_rotvec=rotvec.reshape(B, L, 3), q=q.reshape(B, L, -1)
    )


@functools.partial(jax.jit, static_argnames=("options",))
def _solve(
    problem: TrackingProblem,
    init: TrackingVars,
    weights: TrackingWeights,
    tree: KinematicTree,
    options: SolverOptions,
) -> tuple[TrackingVars, jax.Array]:
    _TRACES["solve"] += 1  # runs only while tracing
    lower, upper, lock = optim.joint_box(options.lock_waist, init.q.dtype, options.limit_factor)
    vel_limit = jnp.asarray(embodiment.g1().vel_limit, dtype=init.q.dtype)
    frames = jnp.maximum(jnp.sum(problem.mask), 1.0)

    def loss_fn(v: TrackingVars) -> tuple[jax.Array, None]:
        terms = _loss_terms(v, problem, weights, tree, vel_limit, options)
        return sum(jnp.sum(r * r) for r in terms.values()) / frames, None  # type: ignore[return-value]

    lrs = TrackingVars(
        q=jnp.asarray(options.lr_q),
        root_pos=jnp.asarray(options.lr_root_pos),
        root_rotvec=jnp.asarray(options.lr_root_rot),
        log_scale=jnp.asarray(options.lr_scale if options.optimise_scale else 0.0),
    )

    def project(v: TrackingVars) -> TrackingVars:
        return _project(v, lower, upper, lock)

    start = project(init)
    if options.warmup_steps > 0:
        start = _warm_start(start, problem, weights, tree, options, lower, upper, lock)
    schedule = optim.AdamSchedule(options.iterations, options.final_lr_fraction)
    final, losses, _ = optim.projected_adam(loss_fn, start, lrs, project, schedule)
    return final, losses


def solve(
    problem: TrackingProblem,
    init: TrackingVars,
    weights: TrackingWeights | None = None,
    options: SolverOptions | None = None,
    tree: KinematicTree | None = None,
) -> tuple[TrackingVars, np.ndarray]:
    """Solve a batch of tracking problems.

    Args:
        problem: Targets and masks, (B, L, ...) padded to a bucket shape.
        init: Warm start (same shapes).
        weights: Cost weights; defaults to ``TrackingWeights()``.
        options: Static options; defaults to ``SolverOptions()``.
        tree: The robot; the cached G1 tree by default.

    Returns:
        ``(vars, losses)``: the solution and the loss per iteration, (iterations,).
    """
    out, losses = _solve(
        problem, init, weights or TrackingWeights(), tree or g1_tree(), options or SolverOptions()
    )
    return out, np.asarray(losses)


def solve_tracking(
    target: np.ndarray,
    keypoint_weight: np.ndarray,
    mask: np.ndarray,
    contact: np.ndarray,
    heading: np.ndarray,
    root_pos0: np.ndarray,
    q_nominal: np.ndarray,
    fps: float,
    frames: tuple[str, ...],
    pairs: tuple[tuple[int, int], ...],
    weights: TrackingWeights,
    options: SolverOptions,
    log_scale0: np.ndarray | None = None,
    scale_index: np.ndarray | None = None,
) -> tuple[TrackingProblem, TrackingVars]:
    """Build the tracking problem from arrays, warm-start it and :func:`solve` it.

    The one place the problem is assembled (retargeting and F_post both call it). Warm start: the
    root at ``root_pos0``, turned by ``heading`` about z, the joints at ``q_nominal``.

    Args:
        target: (B, L, K, 3) targets, m.
        keypoint_weight: (B, K) or (B, L, K) weights.
        mask: (B, L) 1 for real frames.
        contact: (B, L, 2) foot contacts.
        heading: (B, L) warm-start yaw, rad.
        root_pos0: (B, L, 3) warm-start root positions, m.
        q_nominal: (29,) nominal (and warm-start) pose, rad.
        fps: Frame rate, Hz.
        frames: (K,) tracking frames.
        pairs: Keypoint index pairs of the relative costs.
        weights: Cost weights.
        options: Solver settings.
        log_scale0: (S,) initial log scales (default: one fixed 0 per row).
        scale_index: (B,) which scale each row uses (default: its own).

    Returns:
        ``(problem, solution)``; :func:`root_rotation` gives the root orientations.
    """
    B, L = np.shape(mask)
    log_s0 = np.zeros(B, np.float32) if log_scale0 is None else np.asarray(log_scale0, np.float32)
    index = np.arange(B, dtype=np.int32) if scale_index is None else np.asarray(scale_index, np.int32)
    problem = TrackingProblem(
        target=jnp.asarray(target, jnp.float32),
        keypoint_weight=jnp.asarray(keypoint_weight, jnp.float32),
        mask=jnp.asarray(mask, jnp.float32),
        contact=jnp.asarray(contact, jnp.float32),
        log_scale0=jnp.asarray(log_s0),
        scale_index=jnp.asarray(index),
        root_rot0=jnp.asarray(rot_z_np(heading), jnp.float32),
        q_nominal=jnp.asarray(q_nominal, jnp.float32),
        fps=jnp.asarray(fps, jnp.float32),
        frames=frames,
        pairs=pairs,
    )
    init = TrackingVars(
        q=jnp.tile(jnp.asarray(q_nominal, jnp.float32), (B, L, 1)),
        root_pos=jnp.asarray(root_pos0, jnp.float32),
        root_rotvec=jnp.zeros((B, L, 3), jnp.float32),
        log_scale=jnp.asarray(log_s0),
    )
    out, _ = solve(problem, init, weights, options)
    return problem, out


def loss_terms(
    problem: TrackingProblem,
    vars_: TrackingVars,
    weights: TrackingWeights | None = None,
    options: SolverOptions | None = None,
) -> dict[str, float]:
    """Each cost's summed squared residual per frame at a solution (diagnostics)."""
    g = embodiment.g1()
    terms = _loss_terms(
        vars_, problem, weights or TrackingWeights(), g1_tree(), jnp.asarray(g.vel_limit), options
    )
    frames = float(np.maximum(np.asarray(problem.mask).sum(), 1.0))
    return {k: float(jnp.sum(r * r)) / frames for k, r in terms.items()}


def root_rotation(problem: TrackingProblem, vars_: TrackingVars) -> np.ndarray:
    """(B, L, 3, 3) root orientations of a solution."""
    return np.asarray(problem.root_rot0 @ so3_exp(vars_.root_rotvec))
