"""Early terminations: pure functions ``(StepView, **params) -> BoolTensor[N]`` (BeyondMimic's)."""

from __future__ import annotations

import torch

from services.trainer.mdp.view import StepView

__all__ = ["bad_floor_contact", "end_effector_height", "root_height", "root_tilt"]

_END_EFFECTORS = (4, 5, 10, 11)
"""Indices in ``scene.KEY_BODIES`` of the ankles and wrists."""
_NOT_FEET = (0, 1, 2, 3, 6, 7, 8, 9)
"""Indices in ``scene.KEY_BODIES`` of the bodies that must never touch the floor: pelvis, torso,
knees, shoulders, elbows (the wrists may, e.g. to pick from the floor)."""


def _gravity_b(quat: torch.Tensor) -> torch.Tensor:
    w, x, y, z = quat.unbind(-1)
    return -torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)


def root_height(v: StepView, threshold: float = 0.25) -> torch.Tensor:
    """|z_root − ẑ_root| above ``threshold`` m."""
    return torch.abs(v.root_pos[:, 2] - v.ref_root_pos[:, 2]) > threshold


def root_tilt(v: StepView, threshold: float = 0.8) -> torch.Tensor:
    """|g_b − ĝ_b| above ``threshold`` (gravity in the root frame; 0.8 ≈ 47°)."""
    return torch.linalg.norm(_gravity_b(v.root_quat) - _gravity_b(v.ref_root_quat), dim=-1) > threshold


def end_effector_height(
    v: StepView, threshold: float = 0.25, bodies: tuple[int, ...] = _END_EFFECTORS
) -> torch.Tensor:
    """Any of ``bodies`` off the reference's height by more than ``threshold`` m.

    ``bodies`` index ``scene.KEY_BODIES`` (default: the ankles and wrists).
    """
    idx = list(bodies)
    err = torch.abs(v.key_pos[:, idx, 2] - v.ref_key_pos[:, idx, 2])
    return torch.any(err > threshold, dim=-1)


def bad_floor_contact(v: StepView, clearance: float = 0.05) -> torch.Tensor:
    """A body other than the feet and hands (pelvis, torso, knees, shoulders, elbows) at the floor.

    The MJX G1 collides only its feet with the floor (explicit contact pairs), so a fallen body
    would pass through it instead of making a contact a sensor could report; its frame origin
    coming within ``clearance`` m of the floor is the contact test.
    """
    return torch.any(v.key_pos[:, list(_NOT_FEET), 2] < clearance, dim=-1)
