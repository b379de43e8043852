"""``dreamctl trainer train|eval`` in-process: a tiny run, its export, its evaluation, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from protos.embodiment import JOINT_NAMES, TARGET_SOFT_LIMIT_FACTOR, TARGET_SPEED_FACTOR
from services.cli import main


def test_train_then_eval(reference_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    args = ["trainer", "train", "--task", "punch", "--references", str(reference_dir), "--iterations", "1"]
    args += ["--num-envs", "4", "--steps-per-env", "4", "--threads", "1", "--out", str(run)]
    args += ["--root-cutoff-hz", "3", "--push-ramp-steps", "100", "--desired-kl", "0.02"]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert Path(out["policy"]["onnx"]).is_file() and not (run / "policy" / "reference.npz").exists()
    meta = json.loads(Path(out["policy"]["torchscript"]).read_text())["meta"]
    assert meta["root_cutoff_hz"] == 3.0 and meta["ranks"] == 1  # what eval reads back
    assert meta["target_clamps"] == "gateway"  # the default: trained on what the robot is sent
    result = tmp_path / "eval.json"
    args = ["trainer", "eval", "--task", "punch", "--policy", str(run / "policy"), "--references"]
    args += [str(reference_dir), "--num-envs", "4", "--threads", "1", "--out", str(result)]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "| punch |" in printed
    record = json.loads(result.read_text())
    assert record["episodes"] == 4 and 0.0 <= record["success_ratio"] <= 1.0
    assert record["start_lead_s"] is None and record["mode"] == "autonomous"
    assert 0.0 <= record["strict_success_ratio"] <= record["success_ratio"] <= 1.0
    shares = record["clamped_share"]  # joint → share of steps the gateway's clamps cut its target
    assert set(shares) <= set(JOINT_NAMES) and all(0.01 <= v <= 1.0 for v in shares.values())
    assert list(shares.values()) == sorted(shares.values(), reverse=True)
    # where the terminated episodes ended: the phases add up to the terminated share
    phases = record["fall_phase"]
    assert list(phases) == ["before_goal", "goal_window", "after_goal", "hold"]
    assert sum(phases.values()) == pytest.approx(record["terminated_ratio"])
    terms = record["terminations"]  # an episode can end on more than one term at once
    assert {"root_height", "root_tilt", "non_finite"} <= set(terms)
    assert max(terms.values()) <= record["terminated_ratio"] <= sum(terms.values()) + 1e-9
    # episodes started 1 s before t_g, with env 0's episode rendered
    video = tmp_path / "rollout.gif"
    args = ["trainer", "eval", "--task", "punch", "--policy", str(run / "policy"), "--references"]
    args += [str(reference_dir), "--num-envs", "2", "--threads", "1", "--start-lead-s", "1.0"]
    args += ["--video", str(video), "--out", str(result)]
    assert main(args) == 0
    assert json.loads(result.read_text())["start_lead_s"] == 1.0
    from PIL import Image

    with Image.open(video) as gif:
        assert gif.n_frames >= 2 and gif.size == (320, 240)
    args[-1:] = [str(tmp_path / "bad.gif")]
    args[args.index("--start-lead-s") + 1] = "-1"
    assert main(args) == 2
    assert "start_lead_s:" in capsys.readouterr().err


def test_fall_phase_places_a_frame_relative_to_t_g_and_the_clip_end() -> None:
    from services.trainer.evaluate import _phase
    from services.trainer.tasks import make_task

    punch, none = make_task("punch"), make_task("none")  # Punch's window: ±0.5 s = ±25 frames
    assert [_phase(f, 200, 397, punch) for f in (10, 174, 175, 225, 226, 397, 398)] == [
        "before_goal",
        "before_goal",
        "goal_window",
        "goal_window",
        "after_goal",
        "after_goal",
        "hold",
    ]
    assert [_phase(f, 0, 100, none) for f in (0, 100, 101)] == ["clip", "clip", "hold"]


def test_clamped_share_lists_the_joints_cut_on_at_least_one_percent() -> None:
    from services.trainer.evaluate import _clamped_share

    counts = np.zeros(len(JOINT_NAMES))
    counts[JOINT_NAMES.index("left_ankle_roll_joint")] = 92
    counts[JOINT_NAMES.index("right_knee_joint")] = 3
    counts[0] = 0.5
    assert _clamped_share(counts, 100) == {"left_ankle_roll_joint": 0.92, "right_knee_joint": 0.03}
    assert _clamped_share(counts, 0) == {}


@pytest.mark.parametrize(
    ("extra", "field"),
    [
        (["--task", "juggle"], "task"),
        (["--task", "punch", "--iterations", "0"], "iterations"),
        (["--task", "punch", "--num-envs", "0"], "num_envs"),
        (["--task", "punch", "--backend", "bullet"], "backend"),
        (["--task", "punch", "--device", "tpu"], "device"),
        (["--task", "punch", "--desired-kl", "0"], "desired_kl"),
        (["--task", "punch", "--push-ramp-steps", "-1"], "push_ramp_steps"),
        (["--task", "punch", "--step-clamp-ramp", "9", "3"], "step_clamp_ramp_steps"),
        (
            ["--task", "punch", "--step-clamp-ramp", "0", "3", "--target-clamps", "limits"],
            "step_clamp_ramp_steps",
        ),
        (["--task", "punch", "--root-cutoff-hz", "0"], "root_cutoff_hz"),
    ],
)
def test_bad_input_exits_2_naming_the_field(
    reference_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], field: str
) -> None:
    args = ["trainer", "train", "--references", str(reference_dir), "--out", str(tmp_path / "r")]
    if "--iterations" not in extra:
        args += ["--iterations", "1"]
    assert main(args + extra) == 2
    assert f"{field}:" in capsys.readouterr().err


def test_an_unknown_mode_is_refused(
    reference_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["trainer", "train", "--task", "punch", "--references", str(reference_dir), "--iterations", "1"]
    with pytest.raises(SystemExit) as info:
        main([*args, "--out", str(tmp_path / "r"), "--mode", "dance"])
    assert info.value.code == 2 and "--mode: invalid choice" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("choice", "limit_factor", "speed_factor"),
    [
        ("gateway", TARGET_SOFT_LIMIT_FACTOR, TARGET_SPEED_FACTOR),
        ("limits", TARGET_SOFT_LIMIT_FACTOR, None),
        ("step", 1.0, TARGET_SPEED_FACTOR),
        ("none", 1.0, None),
    ],
)
def test_target_clamps_choose_which_of_the_gateway_clamps_training_applies(
    choice: str, limit_factor: float, speed_factor: float | None
) -> None:
    from services.trainer.cli import _target_clamps
    from services.trainer.env import EnvConfig

    cfg = EnvConfig(**_target_clamps(choice))
    assert cfg.target_limit_factor == limit_factor and cfg.target_speed_factor == speed_factor


def test_an_unknown_target_clamps_choice_is_refused(
    reference_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from protos.errors import InvalidInput
    from services.trainer.cli import _target_clamps

    args = ["trainer", "train", "--task", "punch", "--references", str(reference_dir), "--iterations", "1"]
    with pytest.raises(SystemExit) as info:
        main([*args, "--out", str(tmp_path / "r"), "--target-clamps", "soft"])
    assert info.value.code == 2 and "--target-clamps: invalid choice" in capsys.readouterr().err
    with pytest.raises(InvalidInput, match="target_clamps"):
        _target_clamps("soft")
