"""Evaluator: metric definitions on hand-made cases, contrastive training on real clips, end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg

from protos import embodiment
from services.cli import main
from services.prior.evaluation.embedding import (
    Evaluator,
    EvaluatorConfig,
    EvaluatorTrainConfig,
    diversity,
    frechet_distance,
    load_evaluator,
    matching_score,
    r_precision,
    save_evaluator,
    train_evaluator,
)
from services.prior.evaluation.evaluate import (
    DEFAULT_FILTERS,
    SOLE_BELOW_ANKLE_M,
    EvalConfig,
    EvalSample,
    control_errors,
    filter_verdicts,
    g1_skating_ratio,
    on_robot,
    run_eval,
)
from services.prior.training.data import MotionClip

SMALL = EvaluatorConfig(hidden_dim=32, embed_dim=32)


def test_frechet_distance_is_zero_for_identical_sets_and_grows_with_a_shift() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(size=(400, 8))
    assert frechet_distance(a, a) < 1e-9
    assert frechet_distance(a, a + 0.5) == pytest.approx(8 * 0.25, rel=1e-9)  # same Σ: only ‖Δμ‖²
    b = rng.normal(size=(300, 8)) * 1.5 + 0.2
    sa, sb = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    diff = a.mean(0) - b.mean(0)
    scipy_fd = diff @ diff + np.trace(sa + sb - 2 * scipy.linalg.sqrtm(sa @ sb).real)
    assert frechet_distance(a, b) == pytest.approx(scipy_fd, rel=1e-6)
    few = rng.normal(size=(16, 64))  # rank-deficient covariance, as with a few samples
    assert frechet_distance(few, few) < 1e-6 < frechet_distance(few, few + 0.1)


def test_r_precision_of_aligned_embeddings_is_one_and_of_shuffled_ones_chance() -> None:
    rng = np.random.default_rng(1)
    cand = rng.normal(size=(64, 16))
    ids = rng.integers(64, size=4000)
    hits, size = r_precision(cand[ids], ids, cand, pool=32, rng=rng)
    assert size == 32 and np.array_equal(hits, [1.0, 1.0, 1.0])
    hits, _ = r_precision(cand[rng.permutation(ids)], ids, cand, pool=32, rng=rng)
    np.testing.assert_allclose(hits, np.array([1, 2, 3]) / 32, atol=0.015)
    _, size = r_precision(cand[:2], np.array([0, 1]), cand[:2])  # fewer captions than the pool
    assert size == 2
    assert matching_score(cand[ids], cand[ids]) == 0.0
    assert diversity(np.ones((10, 4))) == 0.0 and diversity(np.ones((1, 4))) is None
    assert 0.0 < diversity(cand) < 2 * np.linalg.norm(cand, axis=1).max()


def _case(errors: list[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keypoints off their targets by ``errors`` (m) at the first len(errors) frames of the pelvis."""
    kp, hint = np.zeros((10, 22, 3)), np.zeros((10, 22, 3))
    mask = np.zeros((10, 22), bool)
    for f, e in enumerate(errors):
        kp[f, 0] = (0.0, e, 0.0)
        mask[f, 0] = True
    return kp, hint, mask


def test_control_l2_traj_and_loc_err_follow_omnicontrol() -> None:
    cases = [_case([0.1, 0.2, 0.6, 0.1]), _case([0.3, 0.5]), _case([])]  # 0.5 itself is no failure
    out = control_errors(*zip(*cases, strict=True))
    # per sample: L2 0.25 / 0.4, any > 0.5: 1 / 0, share > 0.5: 0.25 / 0; the empty sample is skipped
    assert out["samples"] == 2
    assert out["control_l2_m"] == pytest.approx((0.25 + 0.4) / 2)
    assert out["traj_err"] == pytest.approx(0.5)
    assert out["loc_err"] == pytest.approx(0.125)
    assert control_errors([], [], [])["control_l2_m"] is None


def test_g1_skating_ratio_uses_sole_height_and_actual_length_and_filters_decide() -> None:
    feet = [embodiment.FEATURE_KEYPOINT_NAMES.index(k) for k in ("left_foot", "right_foot")]
    kp = np.zeros((11, 22, 3))
    kp[:, feet, 2] = SOLE_BELOW_ANKLE_M + 0.01  # soles 1 cm above the floor
    kp[:6, feet[0], 0] = np.arange(6) * 0.05  # 1 m/s at 20 fps for 5 of 10 transitions
    kp[5:, feet[0], 0] = 0.25
    assert g1_skating_ratio(kp) == pytest.approx(0.5)
    lifted = kp.copy()
    lifted[:, feet, 2] += 0.05  # soles at 6 cm: swinging, not skating
    assert g1_skating_ratio(lifted) == 0.0


def test_filters_judge_the_robot_trajectory_with_the_one_registry() -> None:
    """The evaluator's filters are the prior registry's, run on the F_post trajectory."""
    from protos.trajectory import RobotTrajectory
    from services.common.kinematics.keypoints import feature_keypoint_poses
    from services.prior.filters.registry import FILTERS

    assert {f.name for f in DEFAULT_FILTERS} <= FILTERS.keys()
    g = embodiment.g1()
    n = 12
    root = np.tile([0.0, 0.0, g.default_root_height], (n, 1))
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    q = np.tile(g.default_pos, (n, 1))
    kp, _ = feature_keypoint_poses(root, quat, q)
    stand = RobotTrajectory(fps=20.0, root_pos=root, root_quat=quat, joint_pos=q)
    hint, mask = np.zeros((n, 22, 3)), np.zeros((n, 22), bool)
    mask[4, 0] = True
    hint[4, 0] = kp[4, 0]
    far = hint.copy()
    far[4, 0, 0] += 0.3  # the pelvis constraint 0.3 m ahead of where the robot is
    feats = np.zeros((n, 263))
    names = [f.name for f in DEFAULT_FILTERS]
    ok = filter_verdicts(EvalSample(feats, kp, "t", hint, mask, trajectory=stand), DEFAULT_FILTERS)
    assert all(v.passed for v in ok), ok
    bad = filter_verdicts(EvalSample(feats, kp, "t", far, mask, trajectory=stand), DEFAULT_FILTERS)
    assert not bad[names.index("constraint_error")].passed
    assert bad[names.index("constraint_error")].value == pytest.approx(0.3, abs=1e-6)
    low = RobotTrajectory(fps=20.0, root_pos=root - [0.0, 0.0, 0.6], root_quat=quat, joint_pos=q)
    sunk = filter_verdicts(EvalSample(feats, kp, "t", trajectory=low), DEFAULT_FILTERS)
    assert not sunk[names.index("root_height")].passed
    with pytest.raises(ValueError, match="on_robot"):
        filter_verdicts(EvalSample(feats, kp, "t"), DEFAULT_FILTERS)
    assert on_robot([]) == []


@pytest.fixture(scope="module")
def trained_evaluator(feature_clips: list[MotionClip], tmp_path_factory) -> tuple[Path, list[float]]:
    cfg = EvaluatorTrainConfig(steps=40, batch_size=16, lr=1e-3)
    ev, losses = train_evaluator(feature_clips, cfg, SMALL, progress=False)
    return save_evaluator(tmp_path_factory.mktemp("evaluator") / "ev", ev), losses


def test_evaluator_learns_on_real_clips_and_embeds_batch_independently(
    trained_evaluator: tuple[Path, list[float]], feature_clips: list[MotionClip]
) -> None:
    path, losses = trained_evaluator
    # two captions in batches of 16: the multi-positive floor is ≈ log(8) ≈ 2.08, chance log(16) ≈ 2.77
    assert np.mean(losses[-5:]) < np.mean(losses[:5]) - 0.2, (losses[:5], losses[-5:])
    ev = load_evaluator(path)
    assert isinstance(ev, Evaluator) and ev.meta["windows_with_text"] == len(feature_clips)
    assert ev.meta["train_retrieval_top1"] >= 0.75  # nearest caption of a training window is its own
    m = ev.embed_motions([c.features for c in feature_clips])
    short = feature_clips[0].features[:37]
    alone = ev.embed_motions([short])[0]
    batched = ev.embed_motions([feature_clips[1].features, short])[1]  # padded to 120 frames
    np.testing.assert_allclose(alone, batched, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(m, axis=1), 1.0, atol=1e-6)


def test_eval_end_to_end_writes_a_report_with_every_key(
    trained_evaluator: tuple[Path, list[float]], tiny_checkpoint: Path, feature_clips, tmp_path: Path
) -> None:
    box = [c for c in feature_clips if "box" in c.texts[0]]
    crawl = [c for c in feature_clips if "crawl" in c.texts[0]]
    windows = [box[0], crawl[0], crawl[1], MotionClip(crawl[2].features, ())]  # one without text
    cfg = EvalConfig(num_samples=4, batch_size=4, control_keypoints=("pelvis", "right_wrist"))
    meta = {"dataset": "demo-clips", "split": "test"}
    report = run_eval(
        tiny_checkpoint,
        trained_evaluator[0],
        windows,
        tmp_path / "r" / "report.json",
        cfg,
        meta=meta,
        progress=False,
    )
    on_disk = json.loads((tmp_path / "r" / "report.json").read_text())
    assert on_disk["rows"].keys() == report["rows"].keys() == {"real", "text_only", "controlled"}
    for key in (
        "schema",
        "checkpoint",
        "evaluator",
        "dataset",
        "split",
        "preset",
        "config",
        "counts",
        "timings",
    ):
        assert key in on_disk, key
    counts = on_disk["counts"]
    assert (
        counts["windows"],
        counts["windows_with_text"],
        counts["samples"],
        counts["samples_with_text"],
    ) == (4, 3, 4, 3)
    assert counts["captions"] == counts["r_precision_candidates"] == 2
    assert {"load_s", "sample_text_only_s", "sample_controlled_s", "total_s"} <= on_disk["timings"].keys()
    metric_keys = {"fid", "r_precision", "matching_score", "diversity", "skating_ratio", "control_l2_m"}
    metric_keys |= {"traj_err", "loc_err", "controlled_samples", "filters", "samples", "samples_with_text"}
    for name, row in on_disk["rows"].items():
        assert metric_keys <= row.keys(), name
        assert row["samples"] == 4 and row["samples_with_text"] == 3 and row["fid"] >= 0.0
        assert set(row["filters"]) == {"constraint_error", "root_height", "foot_slip", "all"}
        assert set(row["r_precision"]) == {"top1", "top2", "top3"}
    assert on_disk["rows"]["text_only"]["control_l2_m"] is None
    ctl = on_disk["rows"]["controlled"]
    assert ctl["controlled_samples"] == 4 and ctl["control_l2_m"] < 0.1 and ctl["traj_err"] == 0.0
    assert [f["name"] for f in on_disk["filters"]] == ["constraint_error", "root_height", "foot_slip"]
    assert on_disk["filters"][1]["min_height_m"] == 0.25  # the registry's threshold, one place
    table = (tmp_path / "r" / "report.md").read_text()
    assert "| controlled | 4 |" in table and "Traj. err" in table


def test_cli_eval_names_bad_options(tmp_path: Path, capsys) -> None:
    args = ["prior", "eval", "--checkpoint", str(tmp_path), "--dataset", str(tmp_path), "--out", "r.json"]
    assert main(args) == 2
    assert "--dataset" in capsys.readouterr().err
    assert main([*args, "--num-samples", "1"]) == 2
    assert "--num-samples" in capsys.readouterr().err
