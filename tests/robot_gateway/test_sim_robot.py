from __future__ import annotations

import mujoco
import numpy as np
import pytest

from protos.embodiment import JOINT_NAMES, LOCKED_WAIST_JOINTS, g1
from protos.errors import InvalidInput
from protos.robot import STATE_FLAG_DAMPING, STATE_FLAG_OBJECT_VALID, CommandMsg
from services.robot_gateway.safety import damping_command
from services.robot_gateway.sim_robot import SCENES, SceneSpec, SimRobot, build_model, register_scene


def _hold() -> CommandMsg:
    robot = g1()
    return CommandMsg(q=robot.lock_waist(robot.default_pos), kp=robot.kp, kd=robot.kd)


def test_unknown_task_and_bad_rate() -> None:
    with pytest.raises(InvalidInput, match="unknown task"):
        build_model("juggle", 500.0)
    with pytest.raises(InvalidInput, match="physics_hz"):
        build_model("none", 50.0)


def test_registry_is_extensible() -> None:
    register_scene(SceneSpec("test-empty", lambda spec: None))
    try:
        assert build_model("test-empty", 250.0).opt.timestep == pytest.approx(0.004)
    finally:
        SCENES.pop("test-empty")


def test_pd_holds_the_pose_in_the_harness() -> None:
    sim = SimRobot("none", harness=True)
    cmd = _hold()
    for i in range(500):
        sim.apply(cmd, rx_ns=i * 2_000_000)
        sim.step(now_ns=i * 2_000_000)
    state = sim.state(1)
    assert not state.flags & STATE_FLAG_DAMPING
    assert np.abs(state.q - cmd.q).max() < 0.15  # low gains sag under gravity, but hold
    np.testing.assert_allclose(state.imu_quat, [1, 0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(state.accel, [0, 0, 9.81], atol=1e-6)  # specific force at rest
    assert np.abs(state.tau_est).max() > 0


def test_no_command_or_stale_command_is_damping() -> None:
    sim = SimRobot("none", harness=True)
    q0 = sim.q
    sim.step(now_ns=0)
    assert sim.state(1).flags & STATE_FLAG_DAMPING
    sim.apply(_hold(), rx_ns=0)
    sim.step(now_ns=50_000_000)
    assert not sim.damping
    sim.step(now_ns=200_000_000)  # 200 ms old > 100 ms timeout
    assert sim.damping
    for _ in range(500):
        sim.step(now_ns=10**9)
    assert np.abs(sim.q - q0).max() > 0.05  # damped, not held: the arms sag


def test_estop_latches_until_a_reset_never_a_command() -> None:
    sim = SimRobot("none", harness=True)
    sim.apply(_hold(), rx_ns=0)
    sim.estop()
    sim.step(now_ns=0)
    assert sim.damping
    sim.apply(_hold(), rx_ns=1)
    sim.step(now_ns=1)
    assert sim.damping  # still latched
    sim.apply(damping_command(sim.q, 8.0), rx_ns=2)  # the old "acknowledgement" (a forgeable command)
    sim.apply(_hold(), rx_ns=3)
    sim.step(now_ns=3)
    assert sim.damping and sim.estopped
    sim.clear_estop()  # an operator's reset message
    sim.apply(_hold(), rx_ns=4)
    sim.step(now_ns=4)
    assert not sim.damping


def test_damping_is_stable_on_the_light_joints() -> None:
    """Own damping (kd 8) integrated implicitly: an explicit -kd·dq at 200 Hz shook the wrists at 30 rad/s."""
    sim = SimRobot("none", harness=True)
    peak = 0.0
    for i in range(600):  # 3 s with no command
        sim.step(now_ns=i)
        peak = max(peak, float(np.abs(sim.state(1).dq).max()))
    assert sim.damping and peak < 1.0
    state = sim.state(2)
    np.testing.assert_allclose(state.tau_est, -8.0 * state.dq)  # the damping torque is reported


def test_punch_target_pose_in_the_pelvis_frame() -> None:
    sim = SimRobot("punch", harness=True)
    state = sim.state(1)
    assert state.flags & STATE_FLAG_OBJECT_VALID
    np.testing.assert_allclose(state.object_pose, [0.45, 0.0, 0.15, 1, 0, 0, 0], atol=1e-9)
    free = SimRobot("punch")  # on the floor: pelvis at 0.755 m
    np.testing.assert_allclose(free.state(1).object_pose[:3], [0.45, 0.0, 0.245], atol=1e-6)


def test_hold_keeps_the_pelvis_until_hold_s_after_the_first_command_then_lets_go() -> None:
    sim = SimRobot("none", hold_s=0.5)
    start = sim.data.qpos[:3].copy()
    for i in range(250):  # 0.5 s of damping, no command: held, not collapsing
        sim.step(now_ns=i * 2_000_000)
    np.testing.assert_allclose(sim.data.qpos[:3], start, atol=1e-9)
    t0 = 10**9
    for i in range(250):  # commanded for 0.5 s: still held
        now = t0 + i * 2_000_000
        sim.apply(_hold(), rx_ns=now)
        sim.step(now_ns=now)
    assert sim.held(t0 + 498_000_000) and not sim.held(t0 + 500_000_000)
    np.testing.assert_allclose(sim.data.qpos[:3], start, atol=1e-9)
    for i in range(250, 750):  # released: the pelvis moves under gravity and contact
        now = t0 + i * 2_000_000
        sim.apply(_hold(), rx_ns=now)
        sim.step(now_ns=now)
    assert np.abs(sim.data.qpos[:3] - start).max() > 1e-3
    with pytest.raises(InvalidInput, match="hold_s"):
        SimRobot("none", harness=True, hold_s=1.0)


@pytest.mark.parametrize("sides", [("right",), ("left", "right")])
def test_locked_waist_holds_the_torso_when_the_arms_swing_forward(sides: tuple[str, ...]) -> None:
    sim = SimRobot("none", harness=True)
    robot = g1()
    target = robot.lock_waist(robot.default_pos)
    for side in sides:
        target[JOINT_NAMES.index(f"{side}_shoulder_pitch_joint")] = -1.4
        target[JOINT_NAMES.index(f"{side}_elbow_joint")] = 0.0
    cmd = CommandMsg(q=target, kp=robot.kp, kd=robot.kd)
    m, d = sim.model, sim.data
    pelvis, torso = (mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in ("pelvis", "torso_link"))
    locked = [JOINT_NAMES.index(n) for n in LOCKED_WAIST_JOINTS]
    worst_q, worst_tilt = 0.0, 0.0
    for i in range(round(1.5 / sim.dt)):
        now = round(i * sim.dt * 1e9)
        sim.apply(cmd, rx_ns=now)
        sim.step(now_ns=now)
        z_p, z_t = d.xmat[pelvis].reshape(3, 3)[:, 2], d.xmat[torso].reshape(3, 3)[:, 2]
        worst_tilt = max(worst_tilt, float(np.arccos(np.clip(z_p @ z_t, -1.0, 1.0))))
        worst_q = max(worst_q, float(np.abs(sim.q[locked]).max()))
    assert sim.q[JOINT_NAMES.index("right_shoulder_pitch_joint")] < -0.9  # up (sagging ~0.3 rad)
    assert worst_q < 0.02 and worst_tilt < 0.02  # issue 16: locked, not a 0.1 rad spring
    np.testing.assert_array_equal(sim.state(1).tau_est[locked], 0.0)  # the lock, not a motor


def test_a_task_command_places_the_punch_target() -> None:
    sim = SimRobot("punch", harness=True)  # pelvis at (0, 0, 0.85), facing +x: world = start frame
    sim.place_target(np.array([0.3, -0.2, 0.9]))
    np.testing.assert_allclose(sim.object_pos, [0.45, 0.0, 1.0])  # applied by the physics step
    sim.step(now_ns=0)
    np.testing.assert_allclose(sim.object_pos, [0.3, -0.2, 0.9])
    np.testing.assert_allclose(sim.state(1).object_pose, [0.3, -0.2, 0.05, 1, 0, 0, 0], atol=1e-9)
    with pytest.raises(InvalidInput, match="no movable task object"):
        SimRobot("none", harness=True).place_target(np.zeros(3))
    assert SimRobot("none", harness=True).object_pos is None
