"""``dreamctl bench retarget`` on a 2 s crop of a climbing clip: the JSON it prints, never timings."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.cli import main
from services.common.settings import clear_settings_cache
from services.retarget.bench import load_clip, run_benchmark
from services.retarget.config import RetargetConfig
from services.retarget.reference_mink import MinkReferenceConfig
from tests.retarget.build_fixtures import JAX_TEST_CACHE, TEST_RETARGET, enable_test_cache

SUMMARY_KEYS = (
    "ours_fps_per_core",
    "ref_fps_per_core",
    "ratio_fps",
    "ours_kp_err_m",
    "ref_kp_err_m",
    "ours_skate",
    "ref_skate",
    "ours_limit_violations",
)
METHOD_KEYS = (
    "fps_per_core",
    "fps_wall",
    "cpu_s",
    "first_call_s",
    "compile_s",
    "kp_err_mean_m",
    "kp_err_max_m",
    "kp_err_own_scale_m",
    "skate_ratio",
    "skate_sole_points",
    "limit_violations",
)


@pytest.fixture(scope="module")
def climb_file(demo_dir: Path) -> Path:
    files = sorted((demo_dir / "climb" / "seq_0").glob("*.npy"))
    assert files, f"no climbing clip under {demo_dir / 'climb' / 'seq_0'}"
    return files[0]


@pytest.fixture(autouse=True)
def _env(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Iterator[None]:
    monkeypatch.setenv("DREAMCTL_HOME", str(tmp_path / "home"))
    monkeypatch.setenv("DREAMCTL_RETARGET_JAX_CACHE_DIR", str(JAX_TEST_CACHE))
    clear_settings_cache()
    yield
    clear_settings_cache()


def _finite(value: object) -> bool:
    return not isinstance(value, float) or math.isfinite(value)


def test_benchmark_function_reports_both_methods_with_finite_values(climb_file: Path) -> None:
    enable_test_cache()
    config = RetargetConfig(buckets=tuple(TEST_RETARGET["buckets"]), batch_size=TEST_RETARGET["batch_size"])
    clip = load_clip("mocap53", climb_file, config.fps, crop_s=2.0)
    assert clip.num_frames == 61
    ours, ref, summary = run_benchmark(clip, config, MinkReferenceConfig(iterations=3), repeats=1)
    assert ours["method"] == "ours" and ref["method"] == "mink_reference"
    for line in (ours, ref):
        assert line["frames"] == 61
        for key in METHOD_KEYS:
            assert key in line and _finite(line[key]), key
        assert line["limit_violations"] == 0
    assert ref["iterations_per_frame"] == 3.0
    for key in SUMMARY_KEYS:
        assert key in summary and _finite(summary[key]), key
    assert summary["ratio_fps"] == pytest.approx(summary["ours_fps_per_core"] / summary["ref_fps_per_core"])
    assert summary["machine"]["nproc"] >= 1
    json.dumps([ours, ref, summary])  # JSON-ready


def test_cli_prints_one_line_per_method_then_the_summary(
    climb_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "bench.jsonl"
    argv = [
        "bench",
        "retarget",
        "--format",
        "mocap53",
        "--input",
        str(climb_file),
        "--crop-s",
        "2",
        "--repeats",
        "1",
        "--ref-iterations",
        "2",
        "--retarget-config",
        json.dumps(TEST_RETARGET),
        "--out",
        str(out),
    ]
    assert main(argv) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
    methods = [line.get("method") for line in lines[:-1]]
    assert methods == ["ours", "mink_reference", "mink_reference_gmr_stop"]
    assert lines[-1]["gmr_stop_iterations_per_frame"] <= 2.0
    assert set(SUMMARY_KEYS) <= set(lines[-1])
    assert all(_finite(lines[-1][k]) for k in SUMMARY_KEYS)
    assert [json.loads(x) for x in out.read_text().splitlines()] == lines


def test_cli_refuses_a_robot_format(climb_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "retarget", "--format", "g1", "--input", str(climb_file)]) == 2
    assert "format" in capsys.readouterr().err
