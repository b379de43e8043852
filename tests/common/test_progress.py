"""The shared progress log: torn lines skipped, resume truncation, even subsampling."""

from __future__ import annotations

from pathlib import Path

from services.common.progress import ProgressLog, subsample


def test_progress_log_skips_torn_lines_and_truncates_for_a_resume(tmp_path: Path) -> None:
    log = ProgressLog(tmp_path / "run" / "progress.jsonl", ("iteration", "env_steps"))
    assert log.read() == [] and log.last() == {}
    for i in range(5):
        log.append({"iteration": i, "env_steps": 10 * (i + 1)})
    with log.path.open("a") as f:
        f.write('{"iteration": 5, "env_st')  # a worker killed mid-write
    assert [e["iteration"] for e in log.read()] == [0, 1, 2, 3, 4] and log.last()["env_steps"] == 50
    kept = log.keep_until(2)
    assert [e["iteration"] for e in kept] == [0, 1, 2] == [e["iteration"] for e in log.read()]
    log.append({"iteration": 3})  # lacks a required key: not counted
    assert log.last()["iteration"] == 2


def test_subsample_keeps_the_ends_and_spaces_evenly() -> None:
    assert subsample([1, 2, 3], 5) == [1, 2, 3]
    picked = subsample(list(range(101)), 11)
    assert picked == list(range(0, 101, 10))
