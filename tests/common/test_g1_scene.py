from __future__ import annotations

import mujoco
import numpy as np
import pytest

from protos.embodiment import LOCKED_WAIST_JOINTS
from services.common.g1_scene import PHYSICS_DT, PHYSICS_HZ, load_g1_scene_spec, lock_equalities
from services.robot_gateway.sim_node import SimNodeConfig
from services.robot_gateway.sim_robot import SimRobot
from services.trainer.env import EnvConfig
from services.trainer.scene import build_scene_model


def test_one_physics_rate_for_training_evaluation_and_the_sim_robot() -> None:
    assert round(1.0 / PHYSICS_DT) == 200  # DESIGN.md: 200 Hz physics
    trainer = build_scene_model([], EnvConfig().physics_dt).model  # evaluation runs this env too
    sim = SimRobot("none", harness=True)
    assert trainer.opt.timestep == pytest.approx(PHYSICS_DT)
    assert sim.model.opt.timestep == pytest.approx(trainer.opt.timestep)
    assert SimNodeConfig().physics_hz == pytest.approx(PHYSICS_HZ)
    assert EnvConfig().decimation == 4  # 50 Hz policy


def test_the_lock_equalities_hold_each_locked_joint_at_zero() -> None:
    model = load_g1_scene_spec().compile()
    ids = lock_equalities(model)
    assert model.eq_type[ids].tolist() == [int(mujoco.mjtEq.mjEQ_JOINT)] * len(LOCKED_WAIST_JOINTS)
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in model.eq_obj1id[ids]]
    assert names == list(LOCKED_WAIST_JOINTS)
    assert (model.eq_obj2id[ids] == -1).all() and model.eq_active0[ids].all()
    np.testing.assert_array_equal(model.eq_data[ids, :5], 0.0)  # polycoef: q = 0
    assert model.opt.timestep == pytest.approx(PHYSICS_DT)
    with pytest.raises(ValueError, match="waist-lock"):
        lock_equalities(mujoco.MjModel.from_xml_string("<mujoco/>"))
