"""The ``dynamics`` filter: MuJoCo inverse dynamics, centre of pressure, support polygon.

Every clip is the real G1 in MuJoCo; the expected values come from rigid-body statics and the
point-mass ZMP (CoP = CoM − h·a/g under a constant horizontal acceleration of a rigid body).
"""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

from protos import embodiment as emb
from protos.errors import InvalidInput
from protos.rotations import mat_to_quat_np, rot_z_np
from protos.trajectory import RobotTrajectory
from services.prior.filters.dynamics import (
    DynamicsParams,
    analyse,
    centre_of_pressure,
    convex_hull,
    ground_wrench,
    polygon_signed_distance,
)
from services.prior.filters.registry import FILTERS, Filter, FilterContext

FPS = 20.0
G = 9.81
DEMO_CLIP = (
    Path.home() / ".dreamctl/data/demo/g1/whole_body_tracking/sub3_largebox_003_mj.npz"
)  # holosoma's G1 demo clip (``dreamctl data demo``)


def clip(root: np.ndarray, yaw: np.ndarray | float = 0.0, fps: float = FPS) -> RobotTrajectory:
    """The default pose on every frame with the given (T, 3) pelvis positions and yaw."""
    T = len(root)
    quat = mat_to_quat_np(rot_z_np(np.broadcast_to(np.asarray(yaw, dtype=float), (T,))))
    return RobotTrajectory(
        fps=fps, root_pos=root, root_quat=quat, joint_pos=np.tile(emb.g1().default_pos, (T, 1))
    )


def standing(T: int = 40, xy: tuple[float, float] = (0.0, 0.0), yaw: float = 0.0) -> RobotTrajectory:
    return clip(np.tile([xy[0], xy[1], emb.g1().default_root_height], (T, 1)), yaw)


def com_and_mass(traj: RobotTrajectory, frame: int) -> tuple[np.ndarray, float]:
    """MuJoCo's whole-body centre of mass at one frame and the total mass."""
    model = emb.load_model("mjx")
    data = mujoco.MjData(model)
    data.qpos[:] = traj.qpos[frame]
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    return data.subtree_com[1].copy(), float(model.body_subtreemass[1])


def test_centre_of_pressure_is_the_normal_force_weighted_mean() -> None:
    pts = np.array([[0.1, 0.2, 0.0], [-0.3, 0.05, 0.0], [0.2, -0.1, 0.0]])
    forces = np.array([[1.0, -2.0, 50.0], [3.0, 0.5, 120.0], [-1.0, 1.0, 30.0]])
    F = forces.sum(0)
    M = np.cross(pts, forces).sum(0) + np.array([0.0, 0.0, 4.0])  # plus a free moment about z
    expected = (pts[:, :2] * forces[:, 2:]).sum(0) / forces[:, 2].sum()
    np.testing.assert_allclose(centre_of_pressure(F, M), expected, atol=1e-12)
    # the static case: weight m g at the CoM c
    c, mg = np.array([0.03, -0.01, 0.66]), 327.0
    F, M = np.array([0.0, 0.0, mg]), np.cross(c, [0.0, 0.0, mg])
    np.testing.assert_allclose(centre_of_pressure(F, M), c[:2], atol=1e-12)
    assert np.isnan(centre_of_pressure(np.array([0.0, 0.0, -1.0]), np.zeros(3))).all()  # no pulling


def test_convex_hull_and_signed_distance() -> None:
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5], [0.5, 0.0], [0.2, 0.7]], dtype=float)
    hull = convex_hull(square)
    assert len(hull) == 4 and {tuple(p) for p in hull} == {(0, 0), (1, 0), (1, 1), (0, 1)}
    area = 0.5 * sum(a[0] * b[1] - b[0] * a[1] for a, b in zip(hull, np.roll(hull, -1, 0), strict=True))
    assert area == pytest.approx(1.0)  # counter-clockwise
    for p, d in [
        ((0.5, 0.5), 0.5),
        ((0.9, 0.5), 0.1),
        ((1.2, 0.5), -0.2),
        ((2.0, 2.0), -math.sqrt(2)),
        ((1, 0.3), 0),
    ]:
        assert polygon_signed_distance(np.array(p), hull) == pytest.approx(d, abs=1e-12)
    segment = convex_hull(np.array([[0.0, 0.0], [1.0, 0.0], [0.5, 0.0]]))
    assert len(segment) == 2
    assert polygon_signed_distance(np.array([0.5, 0.0]), segment) == 0.0  # a line has no inside
    assert polygon_signed_distance(np.array([0.5, 0.3]), segment) == pytest.approx(-0.3)
    point = convex_hull(np.array([[0.2, 0.1], [0.2, 0.1]]))
    assert polygon_signed_distance(np.array([0.2, 0.5]), point) == pytest.approx(-0.4)


@pytest.mark.parametrize(("xy", "yaw"), [((0.0, 0.0), 0.0), ((0.3, -0.2), math.pi / 2), ((-0.1, 0.4), 2.5)])
def test_standing_still_the_cop_is_the_com_projection(xy: tuple[float, float], yaw: float) -> None:
    traj = standing(12, xy, yaw)
    force, moment, sole = ground_wrench(traj)
    com, mass = com_and_mass(traj, 0)
    np.testing.assert_allclose(force, np.tile([0.0, 0.0, mass * G], (12, 1)), atol=1e-8)
    np.testing.assert_allclose(centre_of_pressure(force, moment), np.tile(com[:2], (12, 1)), atol=1e-9)
    assert np.abs(sole[..., 2]).max() < 0.01  # the default stance stands on the floor


def test_a_constant_horizontal_acceleration_moves_the_cop_back_by_h_a_over_g() -> None:
    T, a = 60, 2.0
    root = np.tile([0.0, 0.0, emb.g1().default_root_height], (T, 1))
    root[:, 0] = 0.5 * a * (np.arange(T) / FPS) ** 2
    traj = clip(root)
    report = analyse(traj)
    com, _ = com_and_mass(traj, 0)
    inner = slice(10, T - 10)  # away from the smoothing's repeated edges
    expected_x = root[inner, 0] + com[0] - com[2] * a / G
    np.testing.assert_allclose(report.cop[inner, 0], expected_x, atol=1e-6)
    np.testing.assert_allclose(report.cop[inner, 1], com[1], atol=1e-9)


def sway(freq_hz: float, amplitude_m: float = 0.05, T: int = 80) -> RobotTrajectory:
    """The whole robot rocking forward and back along x."""
    root = np.tile([0.0, 0.0, emb.g1().default_root_height], (T, 1))
    root[:, 0] = amplitude_m * np.sin(2 * math.pi * freq_hz * np.arange(T) / FPS)
    return clip(root)


def test_the_filter_keeps_standing_and_slow_sway_and_rejects_a_fast_sway() -> None:
    f = Filter("dynamics")
    assert isinstance(f.resolved, DynamicsParams) and "dynamics" in FILTERS
    still = f(FilterContext(standing()))
    assert still.passed and still.value == 1.0 and still.threshold == 0.9
    slow = f(FilterContext(sway(0.2)))  # 5 cm at 0.2 Hz: 8 cm/s², the CoP moves 5 mm
    assert slow.passed and slow.value == 1.0
    # the same path at 1.5 Hz: 4.4 m/s², the CoP swings ±0.3 m, out of the 0.18 m-long feet
    fast = FilterContext(sway(1.5))
    verdict = f(fast)
    assert not verdict.passed and verdict.value is not None and verdict.value < 0.5
    assert "support polygon" in verdict.reason and "< 0.9" in verdict.reason
    report = analyse(fast.trajectory)
    assert report.worst_frame is not None and report.support_distance[report.worst_frame] < -0.1
    assert report.grounded.all()  # rejected for the CoP, not for flight


def test_flight_passes_when_ballistic_and_fails_when_hovering() -> None:
    T, z0 = 10, emb.g1().default_root_height + 0.5
    t = np.arange(T) / FPS
    fall = np.tile([0.0, 0.0, z0], (T, 1))
    fall[:, 2] = z0 + 1.0 - 0.5 * G * t**2  # from 1.5 m above the stance, soles stay above 5 cm
    report = analyse(clip(fall), DynamicsParams(smoothing_s=0.0))
    assert not report.grounded.any()
    assert report.frame_ok.all() and np.abs(report.force).max() < 1e-6 * report.body_weight
    hovering = clip(np.tile([0.0, 0.0, z0], (T, 1)))  # held still in the air: needs m g from nowhere
    hover = analyse(hovering)
    assert not hover.grounded.any() and not hover.frame_ok.any() and np.isnan(hover.support_distance).all()
    verdict = Filter("dynamics")(FilterContext(hovering))
    assert (
        not verdict.passed and verdict.value == 0.0 and "no frame has a centre of pressure" in verdict.reason
    )


@pytest.mark.parametrize(
    ("params", "field"),
    [
        ({"margin_m": -0.01}, "filters.dynamics.params.margin_m"),
        ({"min_share": 1.5}, "filters.dynamics.params.min_share"),
        ({"contact_height_m": 0.0}, "filters.dynamics.params.contact_height_m"),
        ({"smoothing_s": "lots"}, "filters.dynamics.params.smoothing_s"),
        ({"margin": 0.02}, "filters.dynamics.params.margin"),
    ],
)
def test_bad_params_name_the_field(params: dict[str, object], field: str) -> None:
    with pytest.raises(InvalidInput) as exc:
        Filter("dynamics", params)
    assert exc.value.field == field


def test_a_clip_needs_three_frames() -> None:
    with pytest.raises(InvalidInput, match="at least 3 frames"):
        analyse(standing(2))


@pytest.mark.skipif(not DEMO_CLIP.is_file(), reason="demo data not downloaded (dreamctl data demo)")
def test_on_a_real_g1_clip_the_ground_carries_the_weight() -> None:
    from protos.trajectory_formats import from_mjlab_npz

    traj = from_mjlab_npz(DEMO_CLIP).resample(FPS)  # a retargeted box lift, stepping
    report = analyse(traj)
    # over a clip that starts and ends at rest the mean vertical ground force is the weight
    assert report.force[:, 2].mean() == pytest.approx(report.body_weight, rel=0.03)
    assert report.grounded.all()
    assert np.nanmedian(report.support_distance) > 0.0  # the CoP is mostly inside the feet
    assert 0.3 < report.share < 1.0  # and near their edge often (the box is not modelled)


def test_the_cop_matches_the_simulators_contact_forces() -> None:
    """The G1 in the floor scene, position actuators at the default pose, settles and tips forward:
    the inverse-dynamics CoP of the recorded 20 fps clip is where MuJoCo's own contact forces act."""
    model = emb.load_model("mjx", scene=True)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "knees_bent"))
    every = round(1.0 / (FPS * model.opt.timestep))
    qpos, cops = [], []
    for k in range(12 * every):
        data.ctrl[:] = emb.g1().default_pos
        mujoco.mj_step(model, data)
        if k % every:
            continue
        F, M = np.zeros(3), np.zeros(3)
        for i in range(data.ncon):
            c, f6 = data.contact[i], np.zeros(6)
            mujoco.mj_contactForce(model, data, i, f6)
            fw = (1.0 if model.geom_bodyid[c.geom[0]] == 0 else -1.0) * (c.frame.reshape(3, 3).T @ f6[:3])
            F, M = F + fw, M + np.cross(c.pos, fw)
        qpos.append(data.qpos.copy())
        cops.append(centre_of_pressure(F, M))
    report = analyse(RobotTrajectory.from_qpos(np.array(qpos), FPS), DynamicsParams(smoothing_s=0.0))
    err = np.linalg.norm(report.cop - np.array(cops), axis=1)[1:11]  # frame 0 has no past
    assert err.max() < 0.01, err
