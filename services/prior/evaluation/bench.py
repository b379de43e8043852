"""``dreamctl bench prior``: the ``omnicontrol`` preset against the fast default, same model and prompts.

Prompts: half the samples hold the pelvis on a trajectory for the whole clip (a 2 m walk forward
with a slow sway), half put the right wrist at one keyframe (frame 100, in front of the chest),
each with fixed seeds. Reported per preset: seconds per sample (wall clock, both presets in the
same process on the same machine, taking turns batch by batch), Control L2 (mean distance on
constrained entries, m, also per prompt) and the foot-skating ratio of the decoded feet.
Control L2 is measured twice: ``robot_control_l2_m`` on the robot trajectory that F_post makes of
each sample (with the prompt's constraints, ``postprocess.features_to_trajectories``; MuJoCo
forward kinematics of ``root_pos``, ``root_quat``, ``joint_pos``) — what a user of the robot
motion gets — and ``control_l2_m`` on the decoded keypoints (what the guidance reached; issue 15:
the two differ). F_post's time is reported apart (``f_post_s_per_sample``), not in
``s_per_sample``. The last line printed is one JSON object (issue 4).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from protos import embodiment as emb
from protos.metrics import foot_skating_ratio
from protos.motion import FEATURE_FPS
from services.common.kinematics.keypoints import frame_poses
from services.prior.sampling.guidance import PRESETS, Constraint, GuidancePreset, dense_hints
from services.prior.sampling.pipeline import PriorPipeline, load_pipeline
from services.prior.sampling.postprocess import features_to_trajectories

__all__ = ["bench_prior", "robot_control_error", "run_presets"]

_FOOT = (emb.FEATURE_KEYPOINT_NAMES.index("left_foot"), emb.FEATURE_KEYPOINT_NAMES.index("right_foot"))
_SOLE_BELOW_FOOT_M = -emb.FOOT_SOLE_POINTS["heel"][2]


_PROMPT_NAMES = ("pelvis_trajectory", "right_wrist_keyframe")
"""Names of :func:`_prompts`' entries, in order (sample ``r`` uses prompt ``r % 2``)."""


def _prompts(num_frames: int) -> list[tuple[str, list[Constraint]]]:
    frames = tuple(range(num_frames))
    walk = tuple((2.0 * f / num_frames, 0.1 * float(np.sin(f / 15.0)), 0.75) for f in frames)
    key = min(100, num_frames - 1)
    return [
        ("a person walks forward", [Constraint("pelvis", frames, walk)]),
        ("a person punches with the right wrist", [Constraint("right_wrist", (key,), ((0.5, -0.05, 1.0),))]),
    ]


def _skating(keypoints: np.ndarray) -> float:
    feet = keypoints[:, :, _FOOT].copy()
    feet[..., 2] -= _SOLE_BELOW_FOOT_M
    return float(np.mean([foot_skating_ratio(f, FEATURE_FPS) for f in feet]))


_Batch = tuple[list[str], torch.Tensor, torch.Tensor]


def _batches(num_samples: int, num_frames: int, batch: int) -> list[_Batch]:
    """The prompt batches, ``num_samples`` rows (half per prompt), in ``batch``-sized groups."""
    prompts = _prompts(num_frames)
    out = []
    for i in range(0, num_samples, batch):
        hints, masks, texts = [], [], []
        for r in range(i, min(num_samples, i + batch)):
            text, cons = prompts[r % len(prompts)]
            h, m = dense_hints(cons, num_frames)
            hints.append(h)
            masks.append(m)
            texts.append(text)
        out.append((texts, torch.stack(hints), torch.stack(masks)))
    return out


_FRAMES = tuple(f for _, f in emb.FEATURE_KEYPOINTS)


def robot_control_error(
    features: np.ndarray, keypoints: np.ndarray, texts: list[str], hint: np.ndarray, mask: np.ndarray
) -> np.ndarray:
    """F_post with the constraints, then the mean distance on constrained entries by MuJoCo FK, (B,) m.

    Args:
        features: (B, N, 263) raw features.
        keypoints: (B, N, 22, 3) decoded keypoints.
        texts: (B,) prompts.
        hint: (B, N, 22, 3) targets, start frame.
        mask: (B, N, 22) bool.
    """
    trajs, _ = features_to_trajectories(features, keypoints, texts, hint=hint, hint_mask=mask)
    out = np.zeros(len(trajs))
    for b, t in enumerate(trajs):
        pos, _ = frame_poses(_FRAMES, t.root_pos, t.root_quat, t.joint_pos, engine="mujoco")
        d = np.linalg.norm(pos - hint[b], axis=-1)[mask[b]]
        out[b] = float(d.mean()) if d.size else 0.0
    return out


def _by_prompt(e: np.ndarray) -> dict[str, float]:
    return {name: float(e[j :: len(_PROMPT_NAMES)].mean()) for j, name in enumerate(_PROMPT_NAMES)}


def _measure(
    wall: float,
    post: float,
    num_samples: int,
    errs: list[np.ndarray],
    robot: list[np.ndarray],
    kps: list[np.ndarray],
) -> dict:
    e, r = np.concatenate(errs), np.concatenate(robot)
    return {
        "s_per_sample": wall / num_samples,
        "f_post_s_per_sample": post / num_samples,
        "robot_control_l2_m": float(r.mean()),
        "robot_control_l2_by_prompt_m": _by_prompt(r),
        "control_l2_m": float(e.mean()),
        "control_l2_by_prompt_m": _by_prompt(e),
        "skate_ratio": _skating(np.concatenate(kps)),
    }


def run_presets(
    pipe: PriorPipeline,
    presets: dict[str, GuidancePreset],
    num_samples: int,
    num_frames: int,
    batch: int,
    seed: int = 0,
) -> dict[str, dict]:
    """Sample ``num_samples`` clips with every preset and measure them.

    The presets take turns batch by batch (same prompts, same seed per batch), so a change in the
    machine's load during the run affects them alike.
    """
    wall = dict.fromkeys(presets, 0.0)
    post = dict.fromkeys(presets, 0.0)
    errs: dict[str, list[np.ndarray]] = {n: [] for n in presets}
    robot: dict[str, list[np.ndarray]] = {n: [] for n in presets}
    kps: dict[str, list[np.ndarray]] = {n: [] for n in presets}
    for k, (texts, hint, mask) in enumerate(_batches(num_samples, num_frames, batch)):
        for name, preset in presets.items():
            gen = torch.Generator().manual_seed(seed + k * batch)
            t0 = time.perf_counter()
            out = pipe.sample(texts, num_frames, preset, hint, mask, gen)
            wall[name] += time.perf_counter() - t0
            errs[name].append(out.control_error_m.numpy())
            kps[name].append(out.keypoints.numpy())
            t0 = time.perf_counter()
            robot[name].append(
                robot_control_error(
                    out.features.numpy(), out.keypoints.numpy(), texts, hint.numpy(), mask.numpy()
                )
            )
            post[name] += time.perf_counter() - t0
    return {n: _measure(wall[n], post[n], num_samples, errs[n], robot[n], kps[n]) for n in presets}


def bench_prior(
    checkpoint: Path,
    num_samples: int = 32,
    length_s: float = 10.0,
    batch: int = 16,
    omnicontrol: GuidancePreset | None = None,
    fast: GuidancePreset | None = None,
    threads: int | None = None,
) -> dict[str, float]:
    """Run both presets and print one JSON line each, then the summary line; returns the summary."""
    if threads:
        torch.set_num_threads(threads)
    pipe = load_pipeline(checkpoint)
    n = round(length_s * FEATURE_FPS)
    presets = {"omnicontrol": omnicontrol or PRESETS["omnicontrol"], "fast": fast or PRESETS["fast"]}
    results = run_presets(pipe, presets, num_samples, n, batch)
    for name, preset in presets.items():
        line = {"method": name, "preset": preset.to_dict(), "num_samples": num_samples, "frames": n}
        print(json.dumps(line | results[name]), flush=True)
    summary = {
        "omnicontrol_s_per_sample": results["omnicontrol"]["s_per_sample"],
        "fast_s_per_sample": results["fast"]["s_per_sample"],
        "speedup": results["omnicontrol"]["s_per_sample"] / max(results["fast"]["s_per_sample"], 1e-12),
        "omnicontrol_robot_control_l2_m": results["omnicontrol"]["robot_control_l2_m"],
        "fast_robot_control_l2_m": results["fast"]["robot_control_l2_m"],
        "omnicontrol_control_l2_m": results["omnicontrol"]["control_l2_m"],
        "fast_control_l2_m": results["fast"]["control_l2_m"],
        "l2_ratio": results["fast"]["control_l2_m"] / max(results["omnicontrol"]["control_l2_m"], 1e-12),
        "omnicontrol_skate": results["omnicontrol"]["skate_ratio"],
        "fast_skate": results["fast"]["skate_ratio"],
    }
    print(json.dumps(summary), flush=True)
    return summary
