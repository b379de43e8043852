"""Termination terms as pure functions of the step view."""

from __future__ import annotations

from types import SimpleNamespace

import torch

from services.trainer.mdp import terminations as tm
from services.trainer.scene import KEY_BODIES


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
