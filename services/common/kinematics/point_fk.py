"""World positions of chosen points on the robot, with an analytic gradient and Jacobian.

The trajectory optimiser only needs *points* — keypoint frames and sole points — never the full
list of frame poses, so this module computes just the bodies on their kinematic chains and
differentiates them with the geometric Jacobian instead of reverse-mode through the chain:
a point ``p_k`` moved by hinge ``j`` (world axis ``w_j`` through the world anchor ``o_j``) has
``∂p_k/∂q_j = w_j × (p_k − o_j)``, so the gradient of a loss with point cotangents ``g_k`` is
``∂L/∂q_j = w_j · Σ_{k moved by j} (p_k − o_j) × g_k``. Arrays are laid out frames-last inside
(``(3, …, N)``) so that XLA:CPU vectorises over frames; the public functions take and return the
usual frames-first shapes. The results equal ``KinematicTree.forward_kinematics`` (tested).

A point is ``(frame name, offset)``: a body or site of the tree and an offset in that frame, m.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from services.common.kinematics.robot import KinematicTree

__all__ = ["Point", "point_jacobian", "point_positions"]

Point = tuple[str, tuple[float, float, float]]
"""A body or site name and an offset in its frame, m."""


@dataclass(frozen=True)
class _Plan:
    """Static structure: which bodies to compute and which joints move which point."""

    bodies: tuple[int, ...]
    """(P,) body each point is attached to (sites resolved to their body)."""
    sites: tuple[int, ...]
    """(P,) site index of each point, or -1 for a body point."""
    order: tuple[int, ...]
    """Bodies on the points' chains, parents first (world excluded)."""
    joints: tuple[int, ...]
    """(J,) indices into the 29 joints of the hinges on those chains, in ``order``."""
    membership: np.ndarray
    """(J, P) 1 where joint ``joints[i]`` moves point ``k``."""


@functools.lru_cache(maxsize=32)
def _plan(tree_key: tuple, points: tuple[Point, ...]) -> _Plan:
    body_names, site_names, parent, joint_index, site_body = tree_key
    names = body_names + site_names
    bodies, sites = [], []
    for name, _ in points:
        if name not in names:
            raise KeyError(f"no body or site named {name!r} in the G1 model")
        i = names.index(name)
        s = i - len(body_names)
        bodies.append(i if s < 0 else site_body[s])
        sites.append(-1 if s < 0 else s)
    needed: set[int] = set()
    for b in bodies:
        while b >= 0:
            needed.add(b)
            b = parent[b]
    order = tuple(b for b in range(len(body_names)) if b in needed and parent[b] >= 0)
    joints = tuple(joint_index[b] for b in order if joint_index[b] >= 0)
    membership = np.zeros((len(joints), len(points)), np.float32)
    for k, b in enumerate(bodies):
        while b >= 0:
            if joint_index[b] >= 0:
                membership[joints.index(joint_index[b]), k] = 1.0
            b = parent[b]
    return _Plan(tuple(bodies), tuple(sites), order, joints, membership)


def _plan_of(tree: KinematicTree, points: tuple[Point, ...]) -> _Plan:
    key = (tree.body_names, tree.site_names, tree.parent, tree.joint_index, tree.site_body)
    return _plan(key, points)


def _mv(A: jax.Array, v: jax.Array) -> jax.Array:
    """(3, 3, N) matrices times a (3,) or (3, N) vector -> (3, N), written elementwise."""
    return A[:, 0] * v[0] + A[:, 1] * v[1] + A[:, 2] * v[2]


def _mm(A: jax.Array, C: jax.Array) -> jax.Array:
    """(3, 3, N) matrices times a constant (3, 3) -> (3, 3, N), written elementwise."""
    return A[:, 0:1] * C[0:1, :, None] + A[:, 1:2] * C[1:2, :, None] + A[:, 2:3] * C[2:3, :, None]


def _cross(a: jax.Array, b: jax.Array) -> jax.Array:
    """Cross product over the leading axis of (3, ...) arrays."""
    return jnp.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _forward(
    tree: KinematicTree, plan: _Plan, points: tuple[Point, ...], T: jax.Array, R: jax.Array, q: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Frames-last FK: T (3, N), R (3, 3, N), q (29, N) -> points (3, P, N), axes and anchors (3, J, N)."""
    dt = q.dtype
    pos: dict[int, jax.Array] = {}
    rot: dict[int, jax.Array] = {}
    axes: dict[int, jax.Array] = {}
    anchors: dict[int, jax.Array] = {}
    for b in plan.order:
        if b == tree.free_body:
            pos[b], rot[b] = T, R
            continue
        Rp, tp = rot[tree.parent[b]], pos[tree.parent[b]]
        body_rot, body_pos = tree.body_rot[b].astype(dt), tree.body_pos[b].astype(dt)
        j = tree.joint_index[b]
        if j < 0:
            rot[b], pos[b] = _mm(Rp, body_rot), tp + _mv(Rp, body_pos)
            continue
        # R_b = R_p · body_rot · Rot(a, q) = R_p·(A + cos q·B + sin q·D), Rodrigues split by terms.
        a, anchor = tree.joint_axis[b].astype(dt), tree.joint_anchor[b].astype(dt)
        K = jnp.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]], dt)
        aa = jnp.outer(a, a)
        Rb = (
            _mm(Rp, body_rot @ aa)
            + jnp.cos(q[j]) * _mm(Rp, body_rot @ (jnp.eye(3, dtype=dt) - aa))
            + jnp.sin(q[j]) * _mm(Rp, body_rot @ K)
        )
        o = tp + _mv(Rp, body_pos + body_rot @ anchor)
        rot[b], pos[b] = Rb, o - _mv(Rb, anchor)
        axes[j], anchors[j] = _mv(Rp, body_rot @ a), o
    out = []
    for (_, offset), b, s in zip(points, plan.bodies, plan.sites, strict=True):
        local = jnp.asarray(offset, dt)
        if s >= 0:
            local = tree.site_pos[s].astype(dt) + tree.site_rot[s].astype(dt) @ local
        out.append(pos[b] + _mv(rot[b], local))
    n = q.shape[-1]
    empty = jnp.zeros((3, 0, n), dt)
    w = jnp.stack([axes[j] for j in plan.joints], 1) if plan.joints else empty
    o = jnp.stack([anchors[j] for j in plan.joints], 1) if plan.joints else empty
    return jnp.stack(out, 1), w, o


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _points_fl(
    points: tuple[Point, ...], tree: KinematicTree, T: jax.Array, R: jax.Array, q: jax.Array
) -> jax.Array:
    return _forward(tree, _plan_of(tree, points), points, T, R, q)[0]


def _points_fwd(
    points: tuple[Point, ...], tree: KinematicTree, T: jax.Array, R: jax.Array, q: jax.Array
) -> tuple[jax.Array, tuple]:
    p, w, o = _forward(tree, _plan_of(tree, points), points, T, R, q)
    return p, (tree, T, R, q, p, w, o)


def _points_bwd(
    points: tuple[Point, ...], res: tuple, g: jax.Array
) -> tuple[KinematicTree, jax.Array, jax.Array, jax.Array]:
    tree, T, R, q, p, w, o = res
    plan = _plan_of(tree, points)
    mem = jnp.asarray(plan.membership, q.dtype)
    G = jnp.einsum("jk,ckn->cjn", mem, g)  # Σ g_k over the points each joint moves
    S = jnp.einsum("jk,ckn->cjn", mem, _cross(p, g))  # Σ p_k × g_k
    dq_moved = jnp.sum(w * (S - _cross(o, G)), 0)  # (J, N)
    dq = jnp.zeros_like(q)
    if plan.joints:
        dq = dq.at[jnp.asarray(plan.joints)].set(dq_moved)
    local = p - T[:, None]  # p_k = T + R l_k  =>  ∂L/∂R_ij = Σ_k g_ki l_kj, l_k = Rᵀ (p_k − T)
    lk = jnp.stack(
        [R[0, j][None] * local[0] + R[1, j][None] * local[1] + R[2, j][None] * local[2] for j in range(3)]
    )
    dR = jnp.sum(g[:, None] * lk[None], 2)
    return jax.tree.map(jnp.zeros_like, tree), jnp.sum(g, 1), dR, dq


_points_fl.defvjp(_points_fwd, _points_bwd)


def point_positions(
    tree: KinematicTree, points: tuple[Point, ...], root_pos: jax.Array, root_rot: jax.Array, q: jax.Array
) -> jax.Array:
    """World positions of points for N configurations (differentiable; analytic gradient).

    Args:
        tree: The robot.
        points: (P,) ``(frame, offset)`` pairs (static).
        root_pos: (N, 3) pelvis positions, m.
        root_rot: (N, 3, 3) pelvis orientations.
        q: (N, 29) joint angles, rad.

    Returns:
        (N, P, 3) positions, m.
    """
    p = _points_fl(tuple(points), tree, root_pos.T, jnp.moveaxis(root_rot, 0, -1), q.T)
    return jnp.transpose(p, (2, 1, 0))


def point_jacobian(
    tree: KinematicTree, points: tuple[Point, ...], root_pos: jax.Array, root_rot: jax.Array, q: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Positions and their joint Jacobian, for Gauss-Newton steps (not differentiable).

    Args:
        tree: The robot.
        points: (P,) ``(frame, offset)`` pairs (static).
        root_pos: (N, 3) pelvis positions, m.
        root_rot: (N, 3, 3) pelvis orientations.
        q: (N, 29) joint angles, rad.

    Returns:
        ``(pos, jac)``: (N, P, 3) positions and (N, P, 3, 29) ``∂pos/∂q`` (zero columns for joints
        that move no point). The root part is ``∂p/∂root_pos = I`` and, for a body-frame rotation
        ``R ← R·exp(δ)``, ``∂p_k/∂δ_i = (R e_i) × (p_k − root_pos)``.
    """
    points = tuple(points)
    plan = _plan_of(tree, points)
    p, w, o = _forward(tree, plan, points, root_pos.T, jnp.moveaxis(root_rot, 0, -1), q.T)
    mem = jnp.asarray(plan.membership, q.dtype)
    # (3, J, P, N): w_j × (p_k − o_j) for the joints that move point k.
    jac = _cross(w[:, :, None], p[:, None] - o[:, :, None]) * mem[None, :, :, None]
    full = jnp.zeros((3, q.shape[-1], len(points), q.shape[0]), q.dtype)
    if plan.joints:
        full = full.at[:, jnp.asarray(plan.joints)].set(jac)
    return jnp.transpose(p, (2, 1, 0)), jnp.transpose(full, (3, 2, 0, 1))
