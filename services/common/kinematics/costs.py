"""Kinematic costs: each a small pure function returning a residual; weights are arguments.

Shapes: B clips × L frames (padded; ``mask`` (B, L) marks real frames) × K tracked keypoints.
The solver squares and sums residuals; a residual that is zero is satisfied. Conventions:
positions in m, world frame (z up, floor at z = 0), per-frame differences (not divided by dt)
unless a function says otherwise.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = [
    "absolute_position",
    "box_sdf",
    "contact_foot_height",
    "first_difference",
    "floor_penetration",
    "foot_roll",
    "foot_slip",
    "ground_slip",
    "grounded_gate",
    "joint_velocity_limit",
    "obstacle_clearance",
    "pair_distance",
    "point_target",
    "posture",
    "relative_direction",
    "relative_position",
    "robust_factor",
    "rotation_target",
    "scale_prior",
    "smoothness",
]


def _frame_mask(mask: jax.Array, ndim: int) -> jax.Array:
    """(B, L) mask broadcast to a residual of ``ndim`` dims with leading (B, L)."""
    return mask.reshape(mask.shape + (1,) * (ndim - 2))


def robust_factor(err: jax.Array, delta: float) -> jax.Array:
    """Per-keypoint factor that turns a squared distance into a pseudo-Huber loss.

    ``(c·e)² = 2δ(√(e² + δ²) − δ)``: ≈ e² below ``delta``, ≈ 2δ·e (an L1 distance) above it, so a
    few structurally unreachable keypoints do not pull the others off their targets.

    Args:
        err: (...,) distances, m.
        delta: Transition distance, m (> 0).

    Returns:
        (...,) factors ``c`` in (0, 1].
    """
    return jnp.sqrt(2.0 * delta / (jnp.sqrt(err * err + delta * delta) + delta))


def absolute_position(
    robot: jax.Array,
    target: jax.Array,
    keypoint_weight: jax.Array,
    mask: jax.Array,
    weight: float,
    delta: float = 0.0,
) -> jax.Array:
    """Robot keypoints onto (scaled) target positions.

    Args:
        robot: (B, L, K, 3) robot keypoint positions.
        target: (B, L, K, 3) target positions (already scaled).
        keypoint_weight: (B, K) per-keypoint weights (0 disables a keypoint), or (B, L, K) per
            frame and keypoint (F_post weights the request's constrained entries up).
        mask: (B, L) real frames.
        weight: Cost weight.
        delta: 0 for squared distances; > 0 for the pseudo-Huber loss of ``robust_factor``, m.

    Returns:
        (B, L, K, 3) residual.
    """
    kw = keypoint_weight[:, None, :] if keypoint_weight.ndim == 2 else keypoint_weight
    r = (robot - target) * kw[..., None]
    if delta > 0:
        r = r * robust_factor(jnp.sqrt(jnp.sum((robot - target) ** 2, axis=-1) + 1e-12), delta)[..., None]
    return weight * r * _frame_mask(mask, 4)


def relative_position(
    robot: jax.Array, target: jax.Array, pairs: tuple[tuple[int, int], ...], mask: jax.Array, weight: float
) -> jax.Array:
    """Vectors between keypoint pairs (kinematic-chain neighbours) match the target's.

    Args:
        robot: (B, L, K, 3) robot keypoints.
        target: (B, L, K, 3) scaled target keypoints.
        pairs: (P,) (parent, child) keypoint index pairs.
        mask: (B, L) real frames.
        weight: Cost weight.

    Returns:
        (B, L, P, 3) residual.
    """
    a = jnp.asarray([p for p, _ in pairs])
    b = jnp.asarray([c for _, c in pairs])
    r = (robot[:, :, b] - robot[:, :, a]) - (target[:, :, b] - target[:, :, a])
    return weight * r * _frame_mask(mask, 4)


def relative_direction(
    robot: jax.Array, target: jax.Array, pairs: tuple[tuple[int, int], ...], mask: jax.Array, weight: float
) -> jax.Array:
    """Unit directions between keypoint pairs match the target's (scale-free "relative angles").

    Returns:
        (B, L, P, 3) residual: difference of unit vectors.
    """
    a = jnp.asarray([p for p, _ in pairs])
    b = jnp.asarray([c for _, c in pairs])

    def unit(v: jax.Array) -> jax.Array:
        return v / jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True) + 1e-9)

    r = unit(robot[:, :, b] - robot[:, :, a]) - unit(target[:, :, b] - target[:, :, a])
    return weight * r * _frame_mask(mask, 4)


def foot_slip(feet: jax.Array, contact: jax.Array, mask: jax.Array, weight: float) -> jax.Array:
    """Horizontal motion of foot points while the source foot is in contact.

    Args:
        feet: (B, L, F, P, 3) sole points of F feet (P points each).
        contact: (B, L, F) 1 where the source foot is in contact at frames t and t+1.
        mask: (B, L) real frames.
        weight: Cost weight.

    Returns:
        (B, L - 1, F, P, 2) residual, m per frame.
    """
    step = feet[:, 1:, :, :, :2] - feet[:, :-1, :, :, :2]
    on = contact[:, 1:] * contact[:, :-1] * mask[:, 1:, None] * mask[:, :-1, None]
    return weight * step * on[..., None, None]


def ground_slip(
    feet: jax.Array,
    mask: jax.Array,
    fps: float | jax.Array,
    weight: float,
    height: float = 0.06,
    speed: float = 0.4,
    softness: float = 0.01,
) -> jax.Array:
    """Sole points near the floor that slide, whatever the source contacts say.

    A point within ``height`` of the floor moving horizontally faster than ``speed`` scuffs the
    floor: the residual is the excess step, gated by a sigmoid of the height, so the optimiser
    either slows the point or lifts it. Thresholds sit inside the skating metric's (5 cm, 0.5 m/s,
    ``protos.metrics``) so that the metric's transitions are covered with a margin.

    Args:
        feet: (B, L, F, P, 3) sole points.
        mask: (B, L) real frames.
        fps: Frame rate, Hz.
        weight: Cost weight.
        height: Height below which a point counts as grounded, m.
        speed: Horizontal speed allowed near the floor, m/s.
        softness: Width of the height gate, m.

    Returns:
        (B, L - 1, F, P) residual, m per frame.
    """
    step = feet[:, 1:, ..., :2] - feet[:, :-1, ..., :2]
    dist = jnp.sqrt(jnp.sum(step * step, axis=-1) + 1e-12)
    low = jnp.maximum(feet[:, 1:, ..., 2], feet[:, :-1, ..., 2])
    gate = jax.nn.sigmoid((height - low) / softness)
    m = (mask[:, 1:] * mask[:, :-1])[..., None, None]
    return weight * gate * jax.nn.relu(dist - speed / fps) * m


def contact_foot_height(feet: jax.Array, contact: jax.Array, mask: jax.Array, weight: float) -> jax.Array:
    """The lowest sole point of a foot in contact rests on the floor (z = 0).

    Args:
        feet: (B, L, F, P, 3) sole points.
        contact: (B, L, F) source contacts.
        mask: (B, L) real frames.
        weight: Cost weight.

    Returns:
        (B, L, F) residual, m.
    """
    low = jnp.min(feet[..., 2], axis=-1)
    return weight * low * contact * mask[..., None]


def grounded_gate(feet: jax.Array, contact: jax.Array, height: float, softness: float = 0.01) -> jax.Array:
    """1 for a foot that should stand on its sole: in contact, or with its lowest point near the floor.

    The gate is the larger of the source contact and a sigmoid of the lowest sole point's height
    around ``height``; it carries no gradient, so an optimiser cannot escape a cost it gates by
    lifting the foot.

    Args:
        feet: (B, L, F, P, 3) sole points.
        contact: (B, L, F) source contacts (zeros when there are none).
        height: Height of the lowest point below which a foot counts as grounded, m.
        softness: Width of the height gate, m.

    Returns:
        (B, L, F) gate in [0, 1].
    """
    low = jnp.min(feet[..., 2], axis=-1)
    return jax.lax.stop_gradient(jnp.maximum(contact, jax.nn.sigmoid((height - low) / softness)))


def foot_roll(edges: jax.Array, gate: jax.Array, mask: jax.Array, weight: float) -> jax.Array:
    """Sideways tilt of a grounded sole: the sine of its roll about the foot's long axis.

    Heel and toe points lie on the sole's centre line, so costs on them alone leave a grounded
    foot free to roll onto its edge; this residual levels the line across the sole.

    Args:
        edges: (B, L, F, 2, 3) the +y and -y edge points of F soles (``FOOT_EDGE_POINTS``).
        gate: (B, L, F) which feet should be flat (``grounded_gate``).
        mask: (B, L) real frames.
        weight: Cost weight.

    Returns:
        (B, L, F) residual, sin(roll).
    """
    d = edges[..., 0, :] - edges[..., 1, :]
    width = jnp.sqrt(jnp.sum(d * d, axis=-1) + 1e-12)
    return weight * d[..., 2] / width * gate * mask[..., None]


def floor_penetration(points: jax.Array, mask: jax.Array, weight: float) -> jax.Array:
    """Depth below the floor of any of the given points, (B, L, N, 3) -> (B, L, N)."""
    return weight * jax.nn.relu(-points[..., 2]) * mask[..., None]


def smoothness(x: jax.Array, mask: jax.Array, weight: float) -> jax.Array:
    """Second differences over time (acceleration per frame²) of any (B, L, D) signal."""
    acc = x[:, 2:] - 2.0 * x[:, 1:-1] + x[:, :-2]
    m = mask[:, 2:] * mask[:, 1:-1] * mask[:, :-2]
    return weight * acc * m[..., None]


def joint_velocity_limit(
    q: jax.Array,
    vel_limit: jax.Array,
    fps: float | jax.Array,
    mask: jax.Array,
    weight: float,
    margin: float = 0.9,
) -> jax.Array:
    """Joint speed beyond ``margin`` × the limit, rad/s.

    Args:
        q: (B, L, N) joint angles, rad.
        vel_limit: (N,) limits, rad/s.
        fps: Frame rate of ``q``, Hz.
        mask: (B, L) real frames.
        weight: Cost weight.
        margin: Fraction of the limit where the penalty starts.

    Returns:
        (B, L - 1, N) residual, rad/s.
    """
    speed = jnp.abs(q[:, 1:] - q[:, :-1]) * fps
    m = mask[:, 1:] * mask[:, :-1]
    return weight * jax.nn.relu(speed - margin * vel_limit) * m[..., None]


def posture(
    q: jax.Array, q_nominal: jax.Array, joint_weight: jax.Array, mask: jax.Array, weight: float
) -> jax.Array:
    """Pull joints towards a nominal pose (resolves redundancy: wrists, waist), (B, L, N)."""
    return weight * (q - q_nominal) * joint_weight * mask[..., None]


def scale_prior(log_scale: jax.Array, log_scale0: jax.Array, weight: float) -> jax.Array:
    """Keep the optimised link-length scale near its initial estimate, (B, S)."""
    return weight * (log_scale - log_scale0)


# ---------------------------------------------------------------- task costs (prior post-optimisation)


def box_sdf(points: jax.Array, center: jax.Array, rotation: jax.Array, half: jax.Array) -> jax.Array:
    """Signed distance of points to solid boxes (positive outside), m; twin of ``protos.tasks.box_sdf_np``.

    Args:
        points: (B, L, P, 3) query points, m.
        center: (B, M, 3) box centres, m.
        rotation: (B, M, 3, 3) box orientations ``R_world_box``.
        half: (B, M, 3) half extents, m.

    Returns:
        (B, L, P, M) signed distances; the outside norm has a 1e-12 floor so gradients stay finite.
    """
    rel = points[:, :, :, None, :] - center[:, None, None, :, :]
    local = jnp.einsum("blpmi,bmij->blpmj", rel, rotation)
    q = jnp.abs(local) - half[:, None, None, :, :]
    outside = jnp.sqrt(jnp.sum(jnp.square(jax.nn.relu(q)), axis=-1) + 1e-12)
    inside = jnp.minimum(jnp.max(q, axis=-1), 0.0)
    return outside + inside


def obstacle_clearance(
    points: jax.Array,
    center: jax.Array,
    rotation: jax.Array,
    half: jax.Array,
    active: jax.Array,
    point_weight: jax.Array,
    margin: float | jax.Array,
    mask: jax.Array,
    weight: float | jax.Array,
) -> jax.Array:
    """How far points come inside a safety margin of any box: DreamControl's d(x, λ).

    Zero for a point farther than ``margin`` from every active box, else ``margin − sdf``.

    Args:
        points: (B, L, P, 3) robot points (wrists, palms, elbows), m.
        center: (B, M, 3) box centres, m.
        rotation: (B, M, 3, 3) box orientations.
        half: (B, M, 3) half extents, m.
        active: (B, M) 1 for real obstacles, 0 for padding.
        point_weight: (B, P) per-point weights (0 excludes a point).
        margin: λ, m.
        mask: (B, L) real frames.
        weight: Cost weight.

    Returns:
        (B, L, P, M) residual, m.
    """
    d = box_sdf(points, center, rotation, half)
    r = jax.nn.relu(margin - d) * active[:, None, None, :] * point_weight[:, None, :, None]
    return weight * r * _frame_mask(mask, 4)


def point_target(
    points: jax.Array, target: jax.Array, point_weight: jax.Array, weight: float | jax.Array
) -> jax.Array:
    """Points onto targets with a weight per (frame, point): sparse end-effector position targets.

    Args:
        points: (B, L, K, 3) robot points, m.
        target: (B, L, K, 3) targets, m (any value where the weight is 0).
        point_weight: (B, L, K) weights; 0 where there is no target (and on padding frames).
        weight: Cost weight.

    Returns:
        (B, L, K, 3) residual, m.
    """
    return weight * (points - target) * point_weight[..., None]


def rotation_target(
    rotation: jax.Array, target: jax.Array, point_weight: jax.Array, weight: float | jax.Array
) -> jax.Array:
    """Frame orientations onto target orientations: ``R − R*`` (squared norm = 4(1 − cos θ)).

    Args:
        rotation: (B, L, K, 3, 3) robot frame orientations.
        target: (B, L, K, 3, 3) target orientations.
        point_weight: (B, L, K) weights; 0 where there is no target.
        weight: Cost weight.

    Returns:
        (B, L, K, 3, 3) residual.
    """
    return weight * (rotation - target) * point_weight[..., None, None]


def pair_distance(
    a: jax.Array, b: jax.Array, distance: jax.Array, pair_weight: jax.Array, weight: float | jax.Array
) -> jax.Array:
    """Distance between paired points onto a target (inter-hand = box width; inter-foot = constant).

    Args:
        a: (B, L, P, 3) first points, m.
        b: (B, L, P, 3) second points, m.
        distance: (B, L, P) target distances, m.
        pair_weight: (B, L, P) weights; 0 where there is no target.
        weight: Cost weight.

    Returns:
        (B, L, P) residual, m.
    """
    d = jnp.sqrt(jnp.sum(jnp.square(a - b), axis=-1) + 1e-12)
    return weight * (d - distance) * pair_weight


def first_difference(x: jax.Array, mask: jax.Array, weight: float | jax.Array) -> jax.Array:
    """Per-frame steps ``x_{t+1} − x_t`` of any (B, L, D) signal (end-effector path smoothness).

    Returns:
        (B, L − 1, D) residual, in the unit of ``x`` per frame.
    """
    m = mask[:, 1:] * mask[:, :-1]
    return weight * (x[:, 1:] - x[:, :-1]) * m[..., None]
