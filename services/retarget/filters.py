"""Feasibility filters of a dataset build: keyword exclusion before retargeting, metrics after.

Every filter returns ``protos.api_retarget.RejectReason`` s (filter name, measured value,
threshold, message); a clip is kept when it gets none. Thresholds are the fields of
``protos.api_retarget.FilterOptions`` (documented there); a field set to None disables its filter.

Metrics of a clip are a flat mapping: the retargeter's ``RetargetMetrics.as_dict()`` for
retargeted clips, ``robot_metrics`` for robot-native (g1) clips — the latter has no source, so
the keypoint-error and skating-excess filters do not apply to it.
"""

from __future__ import annotations

import re
from collections.abc import Mapping

import numpy as np

from protos import embodiment as emb
from protos.api_retarget import FilterOptions, RejectReason
from protos.human import HumanClip
from protos.metrics import foot_skating_ratio, joint_limit_violations, joint_velocity_violations
from protos.trajectory import RobotTrajectory
from services.common.kinematics.keypoints import frame_poses
from services.retarget.processing import FK_CHUNK_FRAMES
from services.retarget.texts import DEFAULT_EXCLUDE_KEYWORDS, exclusion_reason

__all__ = [
    "METRIC_FILTERS",
    "exclusion_keywords",
    "keyword_rejection",
    "metric_rejections",
    "robot_metrics",
]

METRIC_FILTERS: dict[str, tuple[str, str]] = {
    "max_kp_err_mean_m": ("kp_err_mean_m", "mean keypoint error vs the scaled source, m"),
    "max_kp_err_max_m": ("kp_err_max_m", "largest keypoint error vs the scaled source, m"),
    "max_skate_ratio": ("skate_ratio", "foot-skating ratio"),
    "max_skate_excess": ("skate_excess", "skating ratio above the source's"),
    "max_penetration_m": ("penetration_m", "floor penetration, m"),
    "max_limit_violations": ("limit_violations", "joint position entries outside the limits"),
    "max_velocity_violations": ("velocity_violations", "joint speed entries above the URDF limits"),
}
"""``FilterOptions`` field → (metric key, what it measures). A clip whose metrics lack the key
(a g1 clip has no keypoint error) is not judged by that filter."""

_FEET = ("left_ankle_roll_link", "right_ankle_roll_link")
_SOLE = np.array([emb.FOOT_SOLE_POINTS["heel"], emb.FOOT_SOLE_POINTS["toe"]])


def exclusion_keywords(options: FilterOptions) -> tuple[str, ...]:
    """The exclusion keywords in force: ``options.exclude_keywords`` or the default list."""
    return DEFAULT_EXCLUDE_KEYWORDS if options.exclude_keywords is None else tuple(options.exclude_keywords)


def keyword_rejection(
    clip: HumanClip | RobotTrajectory, options: FilterOptions, name: str = ""
) -> RejectReason | None:
    """The keyword filter (paper §III-A, after PHC): texts, name and source mentioning an exclusion word.

    Args:
        clip: A human clip (its texts, name, source) or a robot trajectory (text, meta texts, source).
        options: Supplies the keywords.
        name: Clip name of a robot trajectory (it has none of its own).

    Returns:
        The rejection, or None to keep the clip.
    """
    keywords = exclusion_keywords(options)
    if not keywords:
        return None
    if isinstance(clip, HumanClip):
        hit = exclusion_reason(clip, keywords)
    else:
        texts: list[str] = [clip.text]
        texts += [t["text"] for t in clip.meta.get("texts", []) if isinstance(t, Mapping) and "text" in t]
        texts += [re.sub(r"[_\-./]+", " ", s) for s in (name, clip.source)]
        hit = exclusion_reason(texts, keywords)
    if hit is None:
        return None
    return RejectReason(
        filter="exclude_keywords",
        value=hit,
        threshold=None,
        message=f"mentions {hit!r}, a motion infeasible without environment context",
    )


def metric_rejections(
    metrics: Mapping[str, float | int | None], options: FilterOptions
) -> list[RejectReason]:
    """Every metric filter a clip fails (empty: keep it).

    Args:
        metrics: The clip's metrics (module doc); ``skate_excess`` is derived from
            ``skate_ratio`` − ``source_skate_ratio`` when both are present.
        options: Thresholds.
    """
    values = dict(metrics)
    if values.get("skate_ratio") is not None and values.get("source_skate_ratio") is not None:
        values["skate_excess"] = float(values["skate_ratio"]) - float(values["source_skate_ratio"])  # type: ignore[arg-type]
    out = []
    for field, (key, what) in METRIC_FILTERS.items():
        threshold = getattr(options, field)
        value = values.get(key)
        if threshold is None or value is None:
            continue
        if float(value) > float(threshold):
            out.append(
                RejectReason(
                    filter=field,
                    value=float(value),
                    threshold=float(threshold),
                    message=f"{what} {float(value):.4g} > {float(threshold):.4g}",
                )
            )
    return out


def robot_metrics(traj: RobotTrajectory) -> dict[str, float | int]:
    """Source-free metrics of a G1 trajectory, defined as in ``Retargeter.measure``.

    Returns:
        ``skate_ratio`` (lowest sole point per foot), ``penetration_m`` (deepest sole point below
        z = 0, ≥ 0), ``limit_violations`` and ``velocity_violations`` (``protos.metrics``).
    """
    g = emb.g1()
    pos, rot = frame_poses(_FEET, traj.root_pos, traj.root_quat, traj.joint_pos, chunk=FK_CHUNK_FRAMES)
    sole = pos[:, :, None, :] + np.einsum("tfij,pj->tfpi", rot, _SOLE)  # (T, 2, 2, 3)
    low = np.argmin(sole[..., 2], axis=-1)[..., None, None]
    lowest = np.take_along_axis(sole, low, axis=2)[:, :, 0]
    return {
        "skate_ratio": foot_skating_ratio(lowest, traj.fps),
        "penetration_m": float(max(0.0, -sole[..., 2].min())),
        "limit_violations": joint_limit_violations(traj.joint_pos, g.pos_lower, g.pos_upper),
        "velocity_violations": joint_velocity_violations(traj.joint_pos, traj.fps, g.vel_limit),
    }
