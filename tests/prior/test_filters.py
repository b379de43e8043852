"""Filters on hand-made trajectories: pass and fail cases report what they measured; box SDFs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protos import embodiment as emb
from protos.errors import InvalidInput
from protos.rotations import mat_to_quat_np, rot_z_np
from protos.tasks import (
    FilterSpec,
    KeypointTarget,
    OrientationTarget,
    Scene,
    SceneObject,
    TaskInstance,
    box_sdf_np,
)
from protos.trajectory import RobotTrajectory
from services.common.kinematics.keypoints import frame_poses
from services.prior.filters.registry import FILTERS, Filter, FilterContext, all_passed, run_filters
from services.prior.tasks import TASKS

T = 40
FPS = 20.0


def standing(
    root_xy: np.ndarray | None = None, yaw: np.ndarray | None = None, height: np.ndarray | None = None
) -> RobotTrajectory:
    """The G1 default pose for T frames, optionally moved (root xy, yaw, pelvis height per frame)."""
    g = emb.g1()
    root = np.tile([0.0, 0.0, g.default_root_height], (T, 1))
    if root_xy is not None:
        root[:, :2] = root_xy
    if height is not None:
        root[:, 2] = height
    quat = mat_to_quat_np(rot_z_np(np.zeros(T) if yaw is None else yaw))
    return RobotTrajectory(fps=FPS, root_pos=root, root_quat=quat, joint_pos=np.tile(g.default_pos, (T, 1)))


def wrist_at(traj: RobotTrajectory, frame: int) -> np.ndarray:
    pos, _ = frame_poses(
        ("right_wrist_yaw_link",), traj.root_pos, traj.root_quat, traj.joint_pos, engine="mujoco"
    )
    return pos[frame, 0]


def instance(**fields: object) -> TaskInstance:
    return TaskInstance(task="pick", text="", num_frames=T, **fields)  # type: ignore[arg-type]


def test_box_sdf_distances() -> None:
    c, half, eye = np.array([1.0, 0.0, 0.5]), np.array([0.2, 0.3, 0.5]), np.eye(3)
    pts = np.array(
        [
            [1.0, 0.0, 0.5],  # centre: -(smallest half extent)
            [1.5, 0.0, 0.5],  # 0.3 beyond the +x face
            [1.0, 0.0, 1.25],  # 0.25 above the top
            [1.5, 0.7, 0.5],  # beyond an edge: sqrt(0.3^2 + 0.4^2)
            [1.1, 0.0, 0.5],  # inside, 0.1 from the +x face
        ]
    )
    np.testing.assert_allclose(box_sdf_np(pts, c, eye, half), [-0.2, 0.3, 0.25, 0.5, -0.1], atol=1e-12)
    R = rot_z_np(math.pi / 2)  # the box's x axis along world y
    np.testing.assert_allclose(box_sdf_np(np.array([1.0, 0.5, 0.5]), c, R, half), 0.3, atol=1e-12)
    obj = SceneObject(name="b", role="box", size=tuple(2 * half), pos=tuple(c), quat=tuple(mat_to_quat_np(R)))
    np.testing.assert_allclose(obj.sdf(np.array([1.0, 0.5, 0.5])), 0.3, atol=1e-9)


def test_jax_box_sdf_matches_numpy() -> None:
    import jax.numpy as jnp

    from services.common.kinematics.costs import box_sdf

    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (1, 4, 5, 3))
    c, half = rng.uniform(-0.3, 0.3, (1, 2, 3)), rng.uniform(0.1, 0.4, (1, 2, 3))
    R = rot_z_np(rng.uniform(-3, 3, (1, 2)))
    got = np.asarray(box_sdf(jnp.asarray(pts), jnp.asarray(c), jnp.asarray(R), jnp.asarray(half)))
    want = np.stack([box_sdf_np(pts, c[0, m], R[0, m], half[0, m]) for m in range(2)], -1)
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_target_error_pass_and_fail() -> None:
    traj = standing()
    w = wrist_at(traj, 10)
    good = KeypointTarget(keypoint="right_wrist", frames=(10,), xyz=(tuple(w + np.array([0.05, 0, 0])),))
    bad = KeypointTarget(keypoint="right_wrist", frames=(10,), xyz=(tuple(w + np.array([0, 0.2, 0])),))
    f = Filter("target_error")
    v = f(FilterContext(traj, instance(targets=(good,))))
    assert v.passed and v.value == pytest.approx(0.05, abs=1e-6) and v.threshold == 0.15
    v = f(FilterContext(traj, instance(targets=(good, bad))))
    assert not v.passed and v.value == pytest.approx(0.2, abs=1e-6)
    assert "right_wrist at frame 10" in v.reason
    # shaping targets are never checked; path targets only with at="all"
    path = bad.model_copy(update={"role": "path"})
    assert f(FilterContext(traj, instance(targets=(good, path)))).passed
    assert not Filter("target_error", {"at": "all"})(
        FilterContext(traj, instance(targets=(good, path)))
    ).passed
    v = Filter("target_error", {"keypoints": ["pelvis"]})(FilterContext(traj, instance(targets=(bad,))))
    assert v.passed and v.value is None


def test_obstacle_clearance_pass_and_fail() -> None:
    traj = standing()
    w = wrist_at(traj, 0)

    def wall(gap: float) -> Scene:
        return Scene(
            objects=(SceneObject(name="wall", role="wall", size=(0.1, 1, 2), pos=(w[0] + gap + 0.05, 0, 1)),)
        )

    f = Filter("obstacle_clearance")
    v = f(FilterContext(traj, instance(scene=wall(0.05))))
    assert v.passed and v.value == pytest.approx(0.05, abs=1e-6)
    v = f(FilterContext(traj, instance(scene=wall(0.01))))
    assert not v.passed and v.value == pytest.approx(0.01, abs=1e-6) and v.threshold == 0.03
    moving = Scene(objects=(SceneObject(name="c", role="cube", size=(1, 1, 1), pos=tuple(w), movable=True),))
    v = f(FilterContext(traj, instance(scene=moving)))
    assert v.passed and v.value is None  # a movable object is not an obstacle


def test_root_height_floor() -> None:
    z = np.full(T, emb.g1().default_root_height)
    z[17] = 0.2
    v = Filter("root_height")(FilterContext(standing(height=z)))
    assert not v.passed and v.value == pytest.approx(0.2) and "frame 17" in v.reason
    assert Filter("root_height")(FilterContext(standing())).passed


def test_grounded_share_of_frames_with_a_sole_on_the_floor() -> None:
    """Issue 15: the lowest sole within 2 cm of the floor (above or below) on >= 90 % of frames."""
    g = emb.g1()
    assert Filter("grounded")(FilterContext(standing())).value == pytest.approx(1.0)
    v = Filter("grounded")(FilterContext(standing(height=np.full(T, g.default_root_height + 0.3))))
    assert not v.passed and v.value == 0.0 and "median lowest sole 0.29" in v.reason
    z = np.full(T, g.default_root_height)
    z[:5] += 0.1  # 5 of 40 frames in the air: 87.5 % grounded
    v = Filter("grounded")(FilterContext(standing(height=z)))
    assert not v.passed and v.value == pytest.approx(35 / 40) and v.threshold == 0.9
    z[3:5] -= 0.15  # two of them now 5 cm below the floor: not grounded either
    assert Filter("grounded")(FilterContext(standing(height=z))).value == pytest.approx(35 / 40)
    z[:3] = g.default_root_height + 0.01  # 1 cm up is on the floor; 38 of 40
    v = Filter("grounded")(FilterContext(standing(height=z)))
    assert v.passed and v.value == pytest.approx(38 / 40)
    jump = Filter("grounded", {"min_share": 0.5, "max_height_m": 0.2})(
        FilterContext(standing(height=np.full(T, g.default_root_height + 0.15)))
    )
    assert jump.passed
    with pytest.raises(InvalidInput, match=r"grounded\.params\.min_share"):
        Filter("grounded", {"min_share": 2})


def test_foot_slip_and_stability() -> None:
    still = FilterContext(standing())
    assert Filter("foot_slip")(still).value == 0.0 and Filter("foot_stability")(still).passed
    slide = np.stack([np.arange(T) / FPS * 1.0, np.zeros(T)], 1)  # 1 m/s with the feet on the floor
    moving = FilterContext(standing(root_xy=slide))
    v = Filter("foot_slip")(moving)
    assert not v.passed and v.value == pytest.approx(1.0)
    v = Filter("foot_stability")(moving)
    assert not v.passed and v.value == pytest.approx((T - 1) / FPS, abs=1e-6)
    drift = np.stack([np.linspace(0, 0.05, T), np.zeros(T)], 1)
    v = Filter("foot_stability")(FilterContext(standing(root_xy=drift)))
    assert v.passed and v.value == pytest.approx(0.05, abs=1e-6)


def test_root_yaw() -> None:
    f = Filter("root_yaw")
    v = f(FilterContext(standing(yaw=np.linspace(0, 0.7, T))))
    assert not v.passed and v.value == pytest.approx(0.7) and v.threshold == pytest.approx(math.pi / 6)
    assert f(FilterContext(standing(yaw=np.linspace(0, -0.3, T)))).passed


def test_wrist_orientation() -> None:
    traj = standing()
    _, rot = frame_poses(
        ("right_wrist_yaw_link",), traj.root_pos, traj.root_quat, traj.joint_pos, engine="mujoco"
    )
    own = tuple(mat_to_quat_np(rot[5, 0]))
    turned = tuple(mat_to_quat_np(rot_z_np(1.0) @ rot[5, 0]))
    f = Filter("wrist_orientation")
    ok = OrientationTarget(keypoint="right_wrist", frames=(5,), quat=(own,))
    v = f(FilterContext(traj, instance(orientations=(ok,))))
    assert v.passed and v.value == pytest.approx(0.0, abs=1e-6)
    bad = OrientationTarget(keypoint="right_wrist", frames=(5,), quat=(turned,))
    v = f(FilterContext(traj, instance(orientations=(bad,))))
    assert not v.passed and v.value == pytest.approx(1.0, abs=1e-6)


def test_joint_limit_and_velocity_counts() -> None:
    traj = standing()
    q = traj.joint_pos.copy()
    q[3, 3] = emb.g1().pos_upper[3] + 0.5  # left knee beyond its limit at one frame
    bad = RobotTrajectory(fps=FPS, root_pos=traj.root_pos, root_quat=traj.root_quat, joint_pos=q)
    assert Filter("joint_limits")(FilterContext(traj)).passed
    v = Filter("joint_limits")(FilterContext(bad))
    assert not v.passed and v.value == 1
    assert Filter("joint_velocity")(FilterContext(bad)).value == 2  # in and out of that frame


def test_registry_and_validation() -> None:
    assert set(FILTERS) >= {"target_error", "obstacle_clearance", "root_height", "foot_slip"}
    with pytest.raises(InvalidInput, match="unknown filter"):
        Filter("nope")
    with pytest.raises(InvalidInput) as err:
        Filter("target_error", {"max_error_m": -1})
    assert err.value.field == "filters.target_error.params.max_error_m"
    with pytest.raises(InvalidInput, match="unknown parameter; known: max_abs_yaw_rad"):
        Filter("root_yaw", {"max_yaw": 1.0})
    with pytest.raises(InvalidInput, match="unknown keypoints"):
        Filter("target_error", {"keypoints": ["right_hand"]})
    with pytest.raises(InvalidInput, match="unknown"):
        Filter("obstacle_clearance", {"frames": ["no_such_link"]})
    assert (
        Filter.from_spec(FilterSpec(name="root_height", params={"min_height_m": 0.5})).resolved.min_height_m
        == 0.5
    )
    v = Filter("target_error")(FilterContext(standing()))
    assert not v.passed and "task instance" in v.reason


def test_template_filters_run_on_a_sample() -> None:
    task = TASKS["deep_squat"]
    extra = task.min_num_frames - T
    sample = task.sample(0, T + extra)
    traj = standing()
    traj = RobotTrajectory(
        fps=FPS,
        root_pos=np.concatenate([traj.root_pos, np.repeat(traj.root_pos[-1:], extra, 0)]),
        root_quat=np.concatenate([traj.root_quat, np.repeat(traj.root_quat[-1:], extra, 0)]),
        joint_pos=np.concatenate([traj.joint_pos, np.repeat(traj.joint_pos[-1:], extra, 0)]),
    )
    verdicts = run_filters(task.filters, FilterContext(traj, sample.instance))
    by_name = {v.name: v for v in verdicts}
    assert list(by_name) == ["target_error", "root_height", "foot_slip", "foot_stability"]
    assert not by_name["target_error"].passed  # standing: the pelvis is ~0.35 m above the squat target
    assert by_name["target_error"].value == pytest.approx(
        np.linalg.norm(traj.root_pos[0] - sample.instance.targets[0].xyz[0]), abs=0.01
    )
    assert all(by_name[n].passed for n in ("root_height", "foot_slip", "foot_stability"))
    assert not all_passed(verdicts)


def test_a_flat_foot_rocking_heel_to_toe_does_not_slip() -> None:
    """Heel and toe swap as the lowest sole point every frame: each point stands still, no slip."""
    t = standing()
    q = t.joint_pos.copy()
    for side in ("left", "right"):
        j = emb.JOINT_NAMES.index(f"{side}_ankle_pitch_joint")
        q[:, j] += 0.01 * np.where(np.arange(T) % 2 == 0, 1.0, -1.0)  # ±0.6°: heel/toe cross
    rocking = RobotTrajectory(fps=FPS, root_pos=t.root_pos, root_quat=t.root_quat, joint_pos=q)
    v = Filter("foot_slip")(FilterContext(rocking))
    assert v.passed and v.value == 0.0, v
