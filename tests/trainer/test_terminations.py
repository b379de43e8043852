"""Termination terms as pure functions of the step view."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import pytest
import torch

from protos.errors import InvalidInput
from services.trainer.env import EnvConfig, G1TrackingEnv
from services.trainer.mdp import terminations as tm
from services.trainer.references import ReferenceBank
from services.trainer.scene import KEY_BODIES
from services.trainer.tasks import make_task
from services.trainer.tasks.base import default_terminations


def _view(heights: dict[str, float]) -> SimpleNamespace:
    key = torch.zeros(1, len(KEY_BODIES), 3)
    key[0, :, 2] = 0.8
    for name, z in heights.items():
        key[0, KEY_BODIES.index(name), 2] = z
    return SimpleNamespace(key_pos=key)


def test_bad_floor_contact_is_any_non_foot_body_at_the_floor() -> None:
    assert not bool(tm.bad_floor_contact(_view({}))[0])  # standing
    feet_and_hands = {"left_ankle_roll_link": 0.0, "right_wrist_yaw_link": 0.02}
    assert not bool(tm.bad_floor_contact(_view(feet_and_hands))[0])  # feet down, a hand on the floor
    for body in ("pelvis", "torso_link", "left_knee_link", "right_elbow_link"):
        assert bool(tm.bad_floor_contact(_view({body: 0.03}))[0]), body
    assert not bool(tm.bad_floor_contact(_view({"left_knee_link": 0.03}), clearance=0.02)[0])


def test_end_effector_height_checks_only_the_given_bodies() -> None:
    ref = _view({})
    raised = _view({"right_wrist_yaw_link": 1.2})  # 0.4 m above the reference
    v = SimpleNamespace(key_pos=raised.key_pos, ref_key_pos=ref.key_pos)
    assert bool(tm.end_effector_height(v)[0])
    ankles = (KEY_BODIES.index("left_ankle_roll_link"), KEY_BODIES.index("right_ankle_roll_link"))
    assert not bool(tm.end_effector_height(v, bodies=ankles)[0])
    assert not bool(tm.end_effector_height(v, threshold=0.5)[0])


def _end_effectors(task_name: str) -> tuple[str, ...]:
    term = next(t for t in make_task(task_name).terminations if t.name == "end_effector_height")
    return tuple(KEY_BODIES[i] for i in term.params["bodies"])


def test_skill_tasks_terminate_on_the_ankles_only() -> None:
    ankles = ("left_ankle_roll_link", "right_ankle_roll_link")
    for name in ("punch", "step_punch", "pick", "deep_squat", "drawer_open", "bimanual_pick"):
        assert _end_effectors(name) == ankles, name
    assert "right_wrist_yaw_link" in _end_effectors("none")  # tracking only: BeyondMimic's four
    with pytest.raises(InvalidInput, match="nose"):
        default_terminations(("nose",))


def test_the_env_ends_episodes_by_the_tasks_termination_list(bank: ReferenceBank) -> None:
    none = replace(make_task("none"), terminations=())
    env = G1TrackingEnv(none, bank, 1, EnvConfig(randomize=False))
    try:
        env.state[0, env._qpos0 + 2] = 0.2  # pelvis on the floor: no listed term ends it
        _, _, done, _ = env.step(torch.zeros(1, 29))
        assert not bool(done[0])
    finally:
        env.close()
    env = G1TrackingEnv(make_task("none"), bank, 1, EnvConfig(randomize=False))
    try:
        env.state[0, env._qpos0 + 2] = 0.2
        _, _, done, extras = env.step(torch.zeros(1, 29))
        assert bool(done[0]) and not bool(extras["time_outs"][0])
    finally:
        env.close()
