from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from protos.embodiment import JOINT_NAMES, LOCKED_WAIST_JOINTS, g1
from services.trainer.env import EnvConfig, G1TrackingEnv
from services.trainer.references import ReferenceBank
from services.trainer.scene import build_scene_model
from services.trainer.tasks import make_task

LOCK_TOLERANCE_RAD = 0.02
"""Issue 16: with the waist locked the torso stays within 0.02 rad of the pelvis."""


def _arms_forward(q: np.ndarray, sides: tuple[str, ...]) -> np.ndarray:
    """``q`` with the given arms raised forward: shoulder pitch −1.4 rad, elbow straight."""
    out = q.copy()
    for side in sides:
        out[JOINT_NAMES.index(f"{side}_shoulder_pitch_joint")] = -1.4
        out[JOINT_NAMES.index(f"{side}_elbow_joint")] = 0.0
    return out


class Gantry:
    """The pelvis held like a G1 hanging in its bring-up gantry, with gravity still on the joints.

    The rope carries the robot's weight (an upward force on the pelvis) and the pelvis is put back
    at its pose after every step. (Resetting the pelvis alone would leave every body in free fall
    during the step: no gravity torque on any joint.)
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Hold the pelvis at its pose in ``data``."""
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "pelvis")
        self.pose = data.qpos[:7].copy()
        data.xfrc_applied[body, :3] = -model.opt.gravity * model.body_subtreemass[body]

    def step(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """One physics step with the pelvis held."""
        mujoco.mj_step(model, data)
        data.qpos[:7], data.qvel[:6] = self.pose, 0.0
        mujoco.mj_kinematics(model, data)


def torso_tilt(model: mujoco.MjModel, data: mujoco.MjData) -> float:
    """Angle between the torso's and the pelvis's z axes, rad (waist roll + pitch; yaw excluded)."""
    z = [
        data.xmat[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, b)].reshape(3, 3)[:, 2]
        for b in ("pelvis", "torso_link")
    ]
    return float(np.arccos(np.clip(z[0] @ z[1], -1.0, 1.0)))


@pytest.mark.parametrize("sides", [("right",), ("left", "right")])
def test_locked_waist_holds_the_torso_when_the_arms_swing_forward(sides: tuple[str, ...]) -> None:
    sc = build_scene_model([])
    m, d = sc.model, mujoco.MjData(sc.model)
    robot = g1()
    q0 = robot.lock_waist(robot.default_pos)
    d.qpos[:7] = [0.0, 0.0, 0.85, 1.0, 0.0, 0.0, 0.0]  # pelvis held in the air, feet free
    d.qpos[sc.qpos_adr] = q0
    d.ctrl[sc.actuator] = _arms_forward(q0, sides)
    gantry = Gantry(m, d)
    waist = sc.qpos_adr[[JOINT_NAMES.index(n) for n in LOCKED_WAIST_JOINTS]]
    shoulder = sc.qpos_adr[JOINT_NAMES.index("right_shoulder_pitch_joint")]
    worst_q, worst_tilt = 0.0, 0.0
    for _ in range(round(1.5 / m.opt.timestep)):
        gantry.step(m, d)
        worst_q = max(worst_q, float(np.abs(d.qpos[waist]).max()))
        worst_tilt = max(worst_tilt, torso_tilt(m, d))
    assert d.qpos[shoulder] < -0.9  # the arm did swing up (and sags ~0.3 rad under gravity)
    assert worst_q < LOCK_TOLERANCE_RAD
    assert worst_tilt < LOCK_TOLERANCE_RAD


def test_the_locked_joints_take_no_pd_command() -> None:
    sc = build_scene_model([])
    m, d = sc.model, mujoco.MjData(sc.model)
    d.qpos[:7] = [0.0, 0.0, 0.85, 1.0, 0.0, 0.0, 0.0]
    d.ctrl[sc.actuator] = 0.5  # every target 0.5 rad away from the zero pose
    mujoco.mj_forward(m, d)
    locked = [JOINT_NAMES.index(n) for n in LOCKED_WAIST_JOINTS]
    driven = [i for i in range(len(JOINT_NAMES)) if i not in locked]
    force = d.actuator_force[sc.actuator]
    np.testing.assert_array_equal(force[locked], 0.0)
    assert np.all(np.abs(force[driven]) > 0.0)
    assert m.eq_active0[sc.lock_eq].all()
    assert not m.eq_active0[np.setdiff1d(np.arange(m.neq), sc.lock_eq)].any()


def test_the_training_env_keeps_the_waist_locked(bank: ReferenceBank) -> None:
    env = G1TrackingEnv(make_task("none"), bank, 2, EnvConfig(randomize=False, adaptive_sampling=False))
    try:
        locked = [JOINT_NAMES.index(n) for n in LOCKED_WAIST_JOINTS]
        worst = 0.0
        for _ in range(50):  # 1 s of the reference replayed through the PD loop
            env.step(torch.zeros(env.num_envs, env.num_actions))
            worst = max(worst, float(env.view().q[:, locked].abs().max()))
        assert worst < LOCK_TOLERANCE_RAD
    finally:
        env.close()
