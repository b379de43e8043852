"""Summarise a trainer run's ``progress.jsonl`` into a Markdown table of iteration blocks.

Usage: ``python scripts/progress_table.py RUN_DIR [--block 100]``. Columns: env steps at the block's
end, mean reward per step, mean episode length, share of episodes terminated early, success ratio
(the paper's criterion) and strict success (5 cm) of eligible episodes, control error, wall time.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _mean(values: list[float]) -> float | None:
    vals = [v for v in values if v is not None]
    return sum(vals) / len(vals) if vals else None


def _fmt(v: float | None, digits: int = 3) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def main() -> None:
    """Print the table."""
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("run", type=Path)
    p.add_argument("--block", type=int, default=100)
    args = p.parse_args()
    rows = [json.loads(x) for x in (args.run / "progress.jsonl").read_text().splitlines() if x.strip()]
    head = ["iterations to", "env steps", "reward / step", "episode (s)", "terminated", "success"]
    head += ["strict (5 cm)", "control error (m)", "wall (min)"]
    print("| " + " | ".join(head) + " |")
    print("|---|---|---|---|---|---|---|---|---|")
    wall = 0.0
    for start in range(0, len(rows), args.block):
        block = rows[start : start + args.block]
        wall += sum(r["iteration_s"] for r in block)
        print(
            f"| {block[-1]['iteration']} | {block[-1]['env_steps'] / 1e6:.2f} M "
            f"| {_fmt(_mean([r['mean_reward'] for r in block]))} "
            f"| {_fmt(_mean([r.get('mean_episode_s') for r in block]), 2)} "
            f"| {_fmt(_mean([r.get('terminated_ratio') for r in block]), 2)} "
            f"| {_fmt(_mean([r.get('success_ratio') for r in block]))} "
            f"| {_fmt(_mean([r.get('strict_success_ratio') for r in block]))} "
            f"| {_fmt(_mean([r.get('control_error_m') for r in block]))} | {wall / 60:.1f} |"
        )


if __name__ == "__main__":
    main()
