"""The env's domain randomisation and per-episode object sizes reach the physics (issue 16)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from protos.embodiment import g1
from protos.tasks import SceneObject
from services.trainer.env import EnvConfig, G1TrackingEnv
from services.trainer.references import ReferenceBank
from services.trainer.scene import MOVABLE_OBJECT_MASS_KG, build_scene_model
from services.trainer.tasks import make_task

_FOOT_GEOMS = {f"{side}_foot{k}_collision" for side in ("left", "right") for k in (1, 2, 3)}


def _standing_contacts(model: mujoco.MjModel) -> list[tuple[str, float]]:
    """(foot geom, contact friction) of the foot-floor contacts of the G1 standing in ``model``."""
    d = mujoco.MjData(model)
    robot = g1()
    d.qpos[:7] = [0.0, 0.0, robot.default_root_height, 1.0, 0.0, 0.0, 0.0]
    adr = build_scene_model([]).qpos_adr
    d.qpos[adr] = robot.lock_waist(robot.default_pos)
    mujoco.mj_forward(model, d)
    out = []
    for c in d.contact[: d.ncon]:
        names = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in (c.geom1, c.geom2)}
        if "floor" in names and names & _FOOT_GEOMS:
            out.append(((names & _FOOT_GEOMS).pop(), float(c.friction[0])))
    return out


def test_friction_randomisation_reaches_the_foot_floor_contact_pairs(bank: ReferenceBank) -> None:
    env = G1TrackingEnv(make_task("none"), bank, 3, EnvConfig(randomize=True), seed=3)
    try:
        base = env.scene.model
        nominal = dict(_standing_contacts(base))
        assert len(nominal) >= 4 and set(nominal.values()) == {1.0}  # scene_mjx.xml: pair friction 1
        floor = mujoco.mj_name2id(base, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        scales = []
        for m in env.models:
            scale = m.geom_friction[floor, 0] / base.geom_friction[floor, 0]
            lo, hi = env.task.domain.friction
            assert lo <= scale <= hi
            scales.append(scale)
            contacts = _standing_contacts(m)
            assert contacts
            for geom, friction in contacts:
                assert friction == pytest.approx(nominal[geom] * scale)
        assert np.ptp(scales) > 0.01  # each env its own draw
    finally:
        env.close()


def _inertia_tensor(model: mujoco.MjModel, body: int) -> np.ndarray:
    flat = np.zeros(9)
    mujoco.mju_quat2Mat(flat, model.body_iquat[body])
    R = flat.reshape(3, 3)
    return R @ np.diag(model.body_inertia[body]) @ R.T


@pytest.mark.parametrize("name", ["cube", "table"])
def test_a_resized_box_has_the_mass_and_inertia_mujoco_compiles_for_it(
    bank: ReferenceBank, name: str
) -> None:
    env = G1TrackingEnv(make_task("pick"), bank, 1, EnvConfig(randomize=False))
    try:
        nominal = {o.name: o for o in env.scene.objects}
        size = np.asarray(nominal[name].size) * np.array([1.5, 0.7, 1.2])
        env._set_sizes(0, {name: size})
        resized = tuple(
            o.model_copy(update={"size": tuple(size)}) if o.name == name else o for o in nominal.values()
        )
        compiled = build_scene_model(resized).model
        m, body = env.models[0], env.scene.object_body_of[name]
        expected_mass = MOVABLE_OBJECT_MASS_KG if nominal[name].movable else 1000.0 * float(np.prod(size))
        assert m.body_mass[body] == pytest.approx(expected_mass)
        assert compiled.body_mass[body] == pytest.approx(expected_mass)
        np.testing.assert_allclose(
            _inertia_tensor(m, body), _inertia_tensor(compiled, body), rtol=1e-9, atol=1e-12
        )
        np.testing.assert_allclose(m.body_ipos[body], compiled.body_ipos[body], atol=1e-12)
        np.testing.assert_allclose(m.body_subtreemass, compiled.body_subtreemass, rtol=1e-9)
        np.testing.assert_allclose(m.body_invweight0[body], compiled.body_invweight0[body], rtol=1e-6)
        g = int(m.body_geomadr[body])
        np.testing.assert_allclose(m.geom_size[g], compiled.geom_size[g])
        assert m.geom_rbound[g] == pytest.approx(compiled.geom_rbound[g])
        env._set_sizes(0, {})  # back to nominal
        np.testing.assert_allclose(m.body_mass, env.scene.model.body_mass)
        np.testing.assert_allclose(m.body_inertia[body], env.scene.model.body_inertia[body], rtol=1e-9)
    finally:
        env.close()


def test_set_box_rejects_a_geom_that_is_not_a_lone_box() -> None:
    from services.common.g1_scene import set_box

    sc = build_scene_model([SceneObject(name="box", role="box", size=(0.2, 0.2, 0.2), pos=(0.5, 0, 0.1))])
    m = sc.model
    foot = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "left_foot1_collision")
    with pytest.raises(ValueError, match="box"):
        set_box(m, foot, np.full(3, 0.1))
