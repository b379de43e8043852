"""F_post honours the request (issue 15): grounded feet from the predicted contacts, constraints met
on the robot's own FK — model-free, on a real G1 clip's features."""

from __future__ import annotations

import numpy as np
import pytest

from protos import embodiment as emb
from protos.motion import FEATURE_FPS, decode_keypoints_np
from services.common.kinematics import solver
from services.common.kinematics.keypoints import frame_poses
from services.prior.sampling.postprocess import (
    FLAT_ANKLE_HEIGHT_M,
    features_to_trajectories,
    foot_contacts,
    ground_keypoints,
)
from services.prior.tasks.geometry import sole_points

N = 60
HOVER_M = 0.3
WRIST = emb.FEATURE_KEYPOINT_NAMES.index("right_wrist")


def _hovering(features: np.ndarray) -> np.ndarray:
    """The clip lifted ``HOVER_M``: root height (dim 3) and every keypoint's height (feature y)."""
    f = features.copy()
    f[:, 3] += HOVER_M
    f[:, 4:67].reshape(len(f), 21, 3)[:, :, 1] += HOVER_M
    return f


@pytest.fixture(scope="module")
def hovering(feature_clips) -> tuple[np.ndarray, np.ndarray]:
    """Features and decoded keypoints of a real lifting clip, hovering ``HOVER_M``."""
    box = [c for c in feature_clips if "box" in c.texts[0]]
    f = _hovering(box[0].features[:N])
    return f, decode_keypoints_np(f[None])[0]


def _lowest_sole(t) -> np.ndarray:  # type: ignore[no-untyped-def]
    return sole_points(t.root_pos, t.root_quat, t.joint_pos).reshape(t.num_frames, 4, 3)[..., 2].min(1)


def _grounded_foot_speed(t, features: np.ndarray) -> float:  # type: ignore[no-untyped-def]
    """Mean horizontal speed of a foot's sole centre over transitions the features call grounded, m/s."""
    centre = sole_points(t.root_pos, t.root_quat, t.joint_pos).mean(axis=2)[..., :2]  # (T, 2, 2)
    speed = np.linalg.norm(np.diff(centre, axis=0), axis=-1) * FEATURE_FPS
    c = features[:, 259:] > 0.5
    on = np.stack([c[:, :2].any(1), c[:, 2:].any(1)], -1)
    both = on[1:] & on[:-1]
    return float(speed[both].mean())


def test_ground_keypoints_lands_grounded_feet_and_never_sinks(hovering) -> None:
    f, kp = hovering
    assert kp[:, [10, 11], 2].min() > HOVER_M  # the input really hovers
    contact = np.stack([f[:, 259:261].max(1), f[:, 261:263].max(1)], -1) > 0.5
    out = ground_keypoints(kp, contact.astype(float), smooth_frames=1)
    feet = out[:, [10, 11], 2]
    grounded = feet[contact]
    assert np.allclose(grounded.min(), FLAT_ANKLE_HEIGHT_M, atol=1e-6)
    assert feet.min() >= FLAT_ANKLE_HEIGHT_M - 1e-9
    lowest = np.where(contact, feet, np.inf).min(1)[contact.any(1)]
    assert np.allclose(lowest, FLAT_ANKLE_HEIGHT_M, atol=1e-6)
    # no contact predicted at all: lowered until the lowest foot touches the floor once
    none = ground_keypoints(kp, np.zeros_like(contact, float), smooth_frames=1)
    assert none[:, [10, 11], 2].min() == pytest.approx(FLAT_ANKLE_HEIGHT_M)
    assert np.allclose(kp[..., 2] - none[..., 2], kp[:, [10, 11], 2].min() - FLAT_ANKLE_HEIGHT_M)


def test_f_post_grounds_a_hovering_clip_and_meets_a_constraint_on_the_robot(hovering) -> None:
    """Row 0: no constraint, must come down to the floor; row 1: a wrist target 0.3 m off the decoded
    wrist, which the robot's FK (MuJoCo) must meet within 2 cm, feet still on the floor."""
    f, kp = hovering
    feats, kps = np.stack([f, f]), np.stack([kp, kp])
    hint = np.zeros((2, N, 22, 3))
    mask = np.zeros((2, N, 22), bool)
    target = kp[40, WRIST] - np.array([0.0, 0.0, HOVER_M]) + np.array([0.15, -0.1, -0.2])
    hint[1, 40, WRIST], mask[1, 40, WRIST] = target, True
    trajs, _ = features_to_trajectories(feats, kps, ["a", "b"], hint=hint, hint_mask=mask)
    for t in trajs:
        low = _lowest_sole(t)
        assert np.mean(np.abs(low) < 0.02) >= 0.9, np.percentile(low, [5, 50, 95])
        assert low.min() > -0.02
        assert _grounded_foot_speed(t, f) < 0.1  # m/s: a grounded foot stays put
        lo, hi = emb.g1().soft_bounds()  # the gateway's soft limit, where it clamps commands
        assert ((t.joint_pos >= lo - 1e-9) & (t.joint_pos <= hi + 1e-9)).all()
    free, held = trajs
    wrist_free, _ = frame_poses(
        ("right_wrist_yaw_link",), free.root_pos, free.root_quat, free.joint_pos, engine="mujoco"
    )
    wrist, _ = frame_poses(
        ("right_wrist_yaw_link",), held.root_pos, held.root_quat, held.joint_pos, engine="mujoco"
    )
    assert np.linalg.norm(wrist[40, 0] - target) < 0.02
    assert np.linalg.norm(wrist_free[40, 0] - target) > 0.1  # the constraint, not the motion, put it there
    # compile-once: other constraints (or none) on the same shapes reuse the compiled solver
    traced = solver.trace_count()
    hint[0, 10:50, 0], mask[0, 10:50, 0] = (0.2, 0.0, 0.7), True
    features_to_trajectories(feats, kps, ["a", "b"], hint=hint, hint_mask=mask)
    features_to_trajectories(feats, kps, ["a", "b"])
    assert solver.trace_count() == traced


def test_foot_contacts_fill_frames_without_a_predicted_contact() -> None:
    """Predicted contacts first; where none: a still lower foot, or (stance) the lower foot anyway."""
    n = 20
    kp = np.zeros((n, 22, 3))
    kp[:, 10] = [0.0, 0.1, 0.3]  # left foot: still, lower
    kp[:, 11] = [0.0, -0.1, 0.4]
    kp[10:, 10, 0] = np.arange(10) * 0.1  # from frame 10 the left foot moves at 2 m/s
    feats = np.zeros((n, 263))
    feats[:3, 261] = 1.0  # right heel predicted down on frames 0-2
    c = foot_contacts(feats, kp, fill_still=False)
    assert c[:3].tolist() == [[0, 1]] * 3 and not c[3:].any()
    still = foot_contacts(feats, kp)
    assert still[:3].tolist() == [[0, 1]] * 3  # a predicted contact is left as it is
    assert still[3:9, 0].all() and not still[11:, 0].any() and not still[3:, 1].any()
    stance = foot_contacts(feats, kp, stance=True)
    assert stance[3:, 0].all() and not stance[3:, 1].any()


def test_f_post_rejects_half_a_hint(hovering) -> None:
    f, kp = hovering
    with pytest.raises(ValueError, match="hint"):
        features_to_trajectories(f[None], kp[None], ["a"], hint=np.zeros((1, N, 22, 3)))
