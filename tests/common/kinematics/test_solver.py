"""The shared trajectory optimiser: recovers a known motion, keeps limits hard, compiles once."""

from __future__ import annotations

from dataclasses import replace

import jax.numpy as jnp
import numpy as np

from protos import embodiment as emb
from protos.rotations import mat_to_quat_np, rot_z_np
from services.common.kinematics import solver
from services.common.kinematics.keypoints import frame_poses

FRAMES = tuple(f for _, f in emb.FEATURE_KEYPOINTS)
PAIRS = tuple((p, k) for k, p in enumerate(emb.SMPL_PARENTS) if p >= 0)


def _known_motion(B: int, L: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    g = emb.g1()
    t = np.linspace(0, 1, L)[None, :, None]
    q = g.lock_waist(
        g.default_pos
        + 0.4 * np.sin(2 * np.pi * (t * rng.uniform(0.3, 1.0, (B, 1, 29)) + rng.uniform(0, 1, (B, 1, 29))))
    )
    q = np.clip(q, g.pos_lower, g.pos_upper)
    root = np.concatenate([0.3 * t.repeat(B, 0), np.zeros((B, L, 1)), np.full((B, L, 1), 0.75)], -1)
    yaw = 0.5 * t[..., 0].repeat(B, 0)
    return q, root, rot_z_np(yaw)


def _problem(
    B: int, L: int, target: np.ndarray, yaw_rot: np.ndarray, mask: np.ndarray
) -> solver.TrackingProblem:
    g = emb.g1()
    return solver.TrackingProblem(
        target=jnp.asarray(target, jnp.float32),
        keypoint_weight=jnp.ones((B, len(FRAMES))),
        mask=jnp.asarray(mask, jnp.float32),
        contact=jnp.zeros((B, L, 2)),
        log_scale0=jnp.zeros(B),
        scale_index=jnp.arange(B),
        root_rot0=jnp.asarray(yaw_rot, jnp.float32),
        q_nominal=jnp.asarray(g.lock_waist(g.default_pos), jnp.float32),
        fps=jnp.asarray(20.0),
        frames=FRAMES,
        pairs=PAIRS,
    )


def _init(B: int, L: int, root: np.ndarray) -> solver.TrackingVars:
    g = emb.g1()
    return solver.TrackingVars(
        q=jnp.tile(jnp.asarray(g.lock_waist(g.default_pos), jnp.float32), (B, L, 1)),
        root_pos=jnp.asarray(root + 0.05, jnp.float32),
        root_rotvec=jnp.zeros((B, L, 3)),
        log_scale=jnp.zeros(B),
    )


def test_recovers_a_known_motion_from_its_keypoints_with_hard_limits() -> None:
    B, L = 2, 32
    q, root, R = _known_motion(B, L)
    target, _ = frame_poses(FRAMES, root, mat_to_quat_np(R), q)
    problem = _problem(B, L, target, R, np.ones((B, L)))
    weights = solver.TrackingWeights(foot_slip=0.0, contact_height=0.0, floor=0.0, posture=0.001)
    opts = solver.SolverOptions(iterations=300, optimise_scale=False)
    out, losses = solver.solve(problem, _init(B, L, root), weights, opts)
    assert losses[-1] < 0.05 * losses[0]
    rot = solver.root_rotation(problem, out)
    got, _ = frame_poses(FRAMES, np.asarray(out.root_pos), mat_to_quat_np(rot), np.asarray(out.q))
    err = np.linalg.norm(got - target, axis=-1)
    assert err.mean() < 0.01, f"mean keypoint error {err.mean():.4f} m"
    g = emb.g1()
    qs = np.asarray(out.q)
    assert ((qs >= g.pos_lower - 1e-6) & (qs <= g.pos_upper + 1e-6)).all()
    locked = [emb.JOINT_NAMES.index(n) for n in emb.LOCKED_WAIST_JOINTS]
    assert np.all(qs[..., locked] == 0.0)


def test_unreachable_targets_still_respect_limits() -> None:
    B, L = 1, 32
    q, root, R = _known_motion(B, L, seed=1)
    target, _ = frame_poses(FRAMES, root, mat_to_quat_np(R), q)
    target[:, :, 21] += np.array([0.0, -3.0, 2.0])  # right wrist 3.6 m away
    out, _ = solver.solve(
        _problem(B, L, target, R, np.ones((B, L))),
        _init(B, L, root),
        options=solver.SolverOptions(iterations=50),
    )
    g = emb.g1()
    qs = np.asarray(out.q)
    assert ((qs >= g.pos_lower - 1e-6) & (qs <= g.pos_upper + 1e-6)).all()


def test_a_limit_factor_keeps_joints_inside_the_soft_box() -> None:
    B, L = 1, 32
    q, root, R = _known_motion(B, L, seed=2)
    g = emb.g1()
    lo, hi = g.soft_bounds(0.9)
    assert ((q < lo) | (q > hi)).any()  # the motion itself leaves the soft box
    target, _ = frame_poses(FRAMES, root, mat_to_quat_np(R), q)
    out, _ = solver.solve(
        _problem(B, L, target, R, np.ones((B, L))),
        _init(B, L, root),
        options=solver.SolverOptions(iterations=50, optimise_scale=False, limit_factor=0.9),
    )
    qs = np.asarray(out.q)
    assert ((qs >= lo - 1e-6) & (qs <= hi + 1e-6)).all()
    i = emb.JOINT_NAMES.index("left_ankle_roll_joint")
    np.testing.assert_allclose(hi[i], 0.9 * g.pos_upper[i], atol=1e-9)  # a symmetric range


def test_compiles_once_per_bucket_shape() -> None:
    B, L = 2, 32
    opts = solver.SolverOptions(iterations=5)
    before = solver.trace_count()
    for seed in range(3):  # different clips, different valid lengths, same bucket
        q, root, R = _known_motion(B, L, seed)
        target, _ = frame_poses(FRAMES, root, mat_to_quat_np(R), q)
        mask = np.zeros((B, L))
        mask[:, : 20 + seed] = 1.0
        solver.solve(
            _problem(B, L, target, R, mask),
            _init(B, L, root),
            solver.TrackingWeights(absolute=1.0 + seed),
            opts,
        )
    assert solver.trace_count() - before <= 1
    q, root, R = _known_motion(B, 64)
    target, _ = frame_poses(FRAMES, root, mat_to_quat_np(R), q)
    solver.solve(_problem(B, 64, target, R, np.ones((B, 64))), _init(B, 64, root), options=opts)
    assert solver.trace_count() - before <= 2  # a new bucket compiles once more


def test_so3_exp_is_a_rotation_and_smooth_at_zero() -> None:
    w = jnp.asarray(np.random.default_rng(0).normal(size=(10, 3)))
    R = np.asarray(solver.so3_exp(w))
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
    np.testing.assert_allclose(np.asarray(solver.so3_exp(jnp.zeros(3))), np.eye(3), atol=1e-7)


def _rolled_stance(L: int, roll: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Standing still at the default pose with both ankles rolled by ``roll``, the low edge 2 mm up."""
    g = emb.g1()
    q = np.tile(g.lock_waist(g.default_pos), (1, L, 1))
    for side in ("left", "right"):
        q[..., emb.JOINT_NAMES.index(f"{side}_ankle_roll_joint")] = roll
    R = rot_z_np(np.zeros((1, L)))
    root = np.tile([0.0, 0.0, 0.8], (1, L, 1))
    feet = ("left_ankle_roll_link", "right_ankle_roll_link")
    pos, rot = frame_poses(feet, root, mat_to_quat_np(R), q, engine="mujoco")
    pts = [*emb.FOOT_SOLE_POINTS.values(), *emb.FOOT_EDGE_POINTS.values()]
    low = min(float((pos[0, 0, f] + rot[0, 0, f] @ np.array(p))[2]) for f in range(2) for p in pts)
    root[..., 2] += 0.002 - low
    return q, root, R


def _grounded_roll_deg(out: solver.TrackingVars, problem: solver.TrackingProblem) -> np.ndarray:
    rot = solver.root_rotation(problem, out)
    feet = ("left_ankle_roll_link", "right_ankle_roll_link")
    _, r = frame_poses(
        feet, np.asarray(out.root_pos), mat_to_quat_np(rot), np.asarray(out.q), engine="mujoco"
    )
    return np.degrees(np.abs(np.arcsin(r[..., 2, 1])))


def test_grounded_feet_stand_on_their_soles_not_on_an_edge() -> None:
    # Keypoints fix where the ankles are, not how the feet roll about them, and a foot on its edge
    # is not below the floor: the foot_roll cost is what levels a grounded sole.
    B, L = 1, 16
    q, root, R = _rolled_stance(L, 0.2)
    target, _ = frame_poses(FRAMES, root, mat_to_quat_np(R), q, engine="mujoco")
    problem = replace(_problem(B, L, target, R, np.ones((B, L))), contact=jnp.ones((B, L, 2)))
    init = solver.TrackingVars(
        q=jnp.asarray(q, jnp.float32),
        root_pos=jnp.asarray(root, jnp.float32),
        root_rotvec=jnp.zeros((B, L, 3)),
        log_scale=jnp.zeros(B),
    )
    weights = solver.TrackingWeights(posture=0.0, contact_height=0.0, foot_roll=0.5)
    assert _grounded_roll_deg(init, problem).min() > 11.0
    # Two feet at sin(0.2) each, weighted 0.5: the cost sees the roll.
    np.testing.assert_allclose(
        solver.loss_terms(problem, init, weights)["foot_roll"], 2 * (0.5 * np.sin(0.2)) ** 2, rtol=1e-3
    )
    for opts in (
        solver.SolverOptions(iterations=150, optimise_scale=False),
        solver.SolverOptions(iterations=150, optimise_scale=False, warmup_steps=4),
    ):
        out, _ = solver.solve(problem, init, weights, opts)
        assert _grounded_roll_deg(out, problem).max() < 1.5
        rot = solver.root_rotation(problem, out)
        got, _ = frame_poses(FRAMES, np.asarray(out.root_pos), mat_to_quat_np(rot), np.asarray(out.q))
        assert np.linalg.norm(got - target, axis=-1).max() < 0.02
