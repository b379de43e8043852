"""Sampling: shapes, CFG, presets, constraints met, F_post to RobotTrajectory."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from protos import embodiment
from protos.errors import InvalidInput
from services.prior.sampling.guidance import PRESETS, Constraint, dense_hints
from services.prior.sampling.pipeline import load_pipeline
from services.prior.sampling.postprocess import features_to_trajectories


def test_fast_preset_meets_keyframe_and_trajectory_constraints(tiny_checkpoint: Path) -> None:
    pipe = load_pipeline(tiny_checkpoint)
    N = 60
    cons = [
        Constraint("right_wrist", (40,), ((0.45, -0.1, 1.0),)),
        Constraint("pelvis", tuple(range(N)), tuple((0.01 * f, 0.0, 0.7) for f in range(N))),
    ]
    hint, mask = dense_hints(cons, N)
    out = pipe.sample(
        ["a person punches with the right wrist"] * 2,
        N,
        PRESETS["fast"],
        hint[None].repeat(2, 1, 1, 1),
        mask[None].repeat(2, 1, 1),
        torch.Generator().manual_seed(0),
    )
    assert out.features.shape == (2, N, 263) and out.keypoints.shape == (2, N, 22, 3)
    wrist = embodiment.FEATURE_KEYPOINT_NAMES.index("right_wrist")
    err = torch.linalg.vector_norm(out.keypoints[:, 40, wrist] - hint[40, wrist], dim=-1)
    assert float(err.max()) < 0.05
    assert float(out.control_error_m.max()) < 0.05


def test_omnicontrol_preset_runs_the_mean_guidance_loop(tiny_checkpoint: Path) -> None:
    pipe = load_pipeline(tiny_checkpoint)
    hint, mask = dense_hints([Constraint("right_wrist", (10,), ((0.4, -0.1, 1.0),))], 20)
    preset = replace(PRESETS["omnicontrol"], steps=10, late_inner_iters=20)
    out = pipe.sample(
        ["a person waves"], 20, preset, hint[None], mask[None], torch.Generator().manual_seed(1)
    )
    unguided = pipe.sample(["a person waves"], 20, preset, None, None, torch.Generator().manual_seed(1))
    wrist = embodiment.FEATURE_KEYPOINT_NAMES.index("right_wrist")
    d_guided = torch.linalg.vector_norm(out.keypoints[0, 10, wrist] - hint[10, wrist])
    d_free = torch.linalg.vector_norm(unguided.keypoints[0, 10, wrist] - hint[10, wrist])
    assert float(d_guided) < float(d_free)


def test_sampling_is_reproducible_with_a_seed(tiny_checkpoint: Path) -> None:
    pipe = load_pipeline(tiny_checkpoint)
    a = pipe.sample(["a person walks"], 16, PRESETS["fast"], generator=torch.Generator().manual_seed(3))
    b = pipe.sample(["a person walks"], 16, PRESETS["fast"], generator=torch.Generator().manual_seed(3))
    assert torch.equal(a.features, b.features)


def test_bad_constraints_name_the_field() -> None:
    with pytest.raises(InvalidInput, match=r"constraints\.0\.keypoint"):
        dense_hints([Constraint("nose", (1,), ((0, 0, 0),))], 10)
    with pytest.raises(InvalidInput, match=r"constraints\.0\.frames"):
        dense_hints([Constraint("pelvis", (10,), ((0, 0, 0),))], 10)
    with pytest.raises(InvalidInput, match=r"constraints\.0\.xyz"):
        dense_hints([Constraint("pelvis", (1, 2, 3), ((0, 0, 0), (1, 1, 1)))], 10)


def test_f_post_turns_real_features_into_a_trajectory(feature_clips) -> None:
    from protos.motion import decode_keypoints_np

    box = [c for c in feature_clips if "box" in c.texts[0]]
    feats = np.stack([box[0].features[:60], box[1].features[:60]])
    kps = decode_keypoints_np(feats)
    trajs, err = features_to_trajectories(feats, kps, ["a", "b"])
    assert len(trajs) == 2 and trajs[0].num_frames == 60 and trajs[0].fps == 20.0
    g = embodiment.g1()
    for t in trajs:
        assert ((t.joint_pos >= g.pos_lower - 1e-9) & (t.joint_pos <= g.pos_upper + 1e-9)).all()
    # Issue 15 trade-off, measured: F_post now pins grounded feet (foot_slip 10) and grounds them
    # (contact_height 10), while this walking clip's contact labels let a "grounded" foot move at up
    # to 0.5 m/s, so the robot lags the decoded walk: mean 0.094 m (foot_slip 3: 0.055 m; before
    # issue 15, with feet costs of 1: < 0.03 m). The bound keeps the motion tracked, not pinned still.
    assert err.mean() < 0.12, err.mean()


def test_omnicontrol_step_follows_calc_grad_scale() -> None:
    """τ = (20 / K)·max(σ², 0.01), K = constrained frames of the most constrained keypoint."""
    from services.prior.sampling.guidance import omnicontrol_step

    mask = torch.zeros(3, 200, 22, dtype=torch.bool)
    mask[0, 100, 5] = True  # one keyframe
    mask[1, :, 0] = True  # a dense trajectory
    mask[1, 10, 7] = True  # plus a keyframe on another keypoint: K is still 200
    tau = omnicontrol_step(mask, 0.5, PRESETS["omnicontrol"]).flatten()
    assert tau.tolist() == pytest.approx([20 * 0.5, 0.1 * 0.5, 20 * 0.5])  # empty mask: K clamped to 1
    assert omnicontrol_step(mask, 1e-4, PRESETS["omnicontrol"]).flatten()[0] == pytest.approx(20 * 0.01)


def test_bench_prior_prints_the_summary_line(tiny_checkpoint: Path, capsys: pytest.CaptureFixture) -> None:
    """``dreamctl bench prior`` runs both presets on the same prompts and ends with the issue's keys."""
    import json

    from services.prior.evaluation.bench import bench_prior

    omni = replace(PRESETS["omnicontrol"], steps=4, late_inner_iters=4)
    fast = replace(PRESETS["fast"], steps=4, final_iters=20)
    summary = bench_prior(tiny_checkpoint, num_samples=2, length_s=2.0, batch=2, omnicontrol=omni, fast=fast)
    lines = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
    assert [x.get("method") for x in lines[:2]] == ["omnicontrol", "fast"]
    assert set(lines[0]["control_l2_by_prompt_m"]) == {"pelvis_trajectory", "right_wrist_keyframe"}
    assert lines[-1] == summary
    keys = {"omnicontrol_s_per_sample", "fast_s_per_sample", "speedup", "omnicontrol_control_l2_m"}
    keys |= {"fast_robot_control_l2_m", "omnicontrol_robot_control_l2_m"}  # issue 15: on the robot
    assert keys | {"fast_control_l2_m", "l2_ratio"} <= set(summary)
    assert set(lines[1]["robot_control_l2_by_prompt_m"]) == {"pelvis_trajectory", "right_wrist_keyframe"}
    assert lines[1]["f_post_s_per_sample"] > 0
    assert summary["speedup"] > 0 and all(v == v for v in summary.values())  # no NaN


def test_bone_term_keeps_the_forearm_when_the_wrist_is_dragged(tiny_checkpoint: Path) -> None:
    """Without the bone term the guided wrist stretches its forearm; with it the length holds."""
    from services.prior.sampling.guidance import bone_lengths

    pipe = load_pipeline(tiny_checkpoint)
    far = Constraint("right_wrist", (30,), ((0.6, -0.3, 1.1),))
    hint, mask = dense_hints([far], 60)
    forearm = embodiment.FEATURE_KEYPOINT_NAMES.index("right_wrist") - 1  # bone index of (elbow, wrist)
    stretch = {}
    for w in (0.0, 1.0):
        preset = replace(PRESETS["fast"], steps=8, bone_weight=w)
        out = pipe.sample(["a person reaches"] * 2, 60, preset, hint[None].repeat(2, 1, 1, 1),
                          mask[None].repeat(2, 1, 1), torch.Generator().manual_seed(3))  # fmt: skip
        assert float(out.control_error_m.max()) < 0.15, (w, out.control_error_m)
        lengths = bone_lengths(out.keypoints)[:, :, forearm]  # (B, N)
        stretch[w] = float((lengths[:, 30] / lengths.median(dim=1).values - 1).abs().mean())
    assert stretch[1.0] < 0.5 * stretch[0.0], stretch


def test_x0_refinement_stops_each_row_on_its_own(tiny_checkpoint: Path) -> None:
    """A row that meets its constraints leaves the refinement: batched = alone, for that row."""
    pipe = load_pipeline(tiny_checkpoint)
    x = torch.randn(2, 40, pipe.mean.numel(), generator=torch.Generator().manual_seed(0))
    kp0 = embodiment.FEATURE_KEYPOINT_NAMES.index("pelvis")
    from protos.motion import decode_keypoints_torch

    start = decode_keypoints_torch(pipe.denormalize(x))[:, 10, kp0]
    hint = torch.zeros(2, 40, 22, 3)
    mask = torch.zeros(2, 40, 22, dtype=torch.bool)
    hint[0, 10, kp0] = start[0] + torch.tensor([0.02, 0.0, 0.0])  # easy: 2 cm away
    hint[1, 10, kp0] = start[1] + torch.tensor([1.5, 0.0, 0.0])  # hard: 1.5 m away
    mask[:, 10, kp0] = True
    both = pipe._guide_x0(x, hint, mask, 200, 0.01, tol=0.01, bone_weight=1.0)
    alone = pipe._guide_x0(x[:1], hint[:1], mask[:1], 200, 0.01, tol=0.01, bone_weight=1.0)
    assert torch.equal(both[:1], alone)
    err = (decode_keypoints_torch(pipe.denormalize(both))[:, 10, kp0] - hint[:, 10, kp0]).norm(dim=-1)
    assert float(err[0]) < 0.01
