"""``dreamctl bench prior-server`` end to end on the tiny checkpoint, reduced: a real server process."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.cli import build_parser
from services.prior.evaluation.bench_server import BenchConfig, bench_prior_server


def test_cli_registers_serve_worker_and_bench() -> None:
    parser = build_parser()
    serve = parser.parse_args(["serve", "prior", "--checkpoint", "a", "--checkpoint", "b", "--port", "9"])
    assert serve.checkpoint == ["a", "b"] and serve.port == 9 and serve.func.__name__ == "_serve"
    assert parser.parse_args(["prior", "worker", "--max-jobs", "1"]).func.__name__ == "_worker"
    bench = parser.parse_args(["bench", "prior-server", "--checkpoint", "c", "--clients", "2"])
    assert (bench.clients, bench.requests, bench.samples) == (2, 20, 4)


def test_bench_prints_the_summary_last(tiny_checkpoint: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = BenchConfig(
        checkpoint=str(tiny_checkpoint), clients=2, requests=2, samples=2, length_s=1.0, threads=1
    )
    summary = bench_prior_server(cfg)
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    keys = {"p50_ms", "p99_ms", "served_samples_per_s", "offline_samples_per_s", "ratio"}
    assert set(last) == keys | {"robot_control_l2_m", "decoded_control_l2_m"}
    assert last["robot_control_l2_m"] is None  # no trajectories asked for: no robot figure
    assert last["decoded_control_l2_m"] > 0
    assert last == pytest.approx(summary)
    assert 0 < last["p50_ms"] <= last["p99_ms"] and last["ratio"] > 0
