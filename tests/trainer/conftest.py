"""Trainer fixtures: a reference batch on disk made from the demo G1 clip."""

from __future__ import annotations

from pathlib import Path

import pytest

from protos.trajectory import RobotTrajectory
from services.trainer.references import ReferenceBank, load_trajectories


@pytest.fixture(scope="session")
def reference_dir(tmp_path_factory: pytest.TempPathFactory, demo_g1_clip: RobotTrajectory) -> Path:
    """Two RobotTrajectory files on disk: the demo clip's first and second halves (at 50 fps)."""
    out = tmp_path_factory.mktemp("references")
    n = demo_g1_clip.num_frames
    for i, (a, b) in enumerate(((0, n // 2 + 40), (n // 2 - 40, n))):
        clip = RobotTrajectory(
            fps=demo_g1_clip.fps,
            root_pos=demo_g1_clip.root_pos[a:b] - [*demo_g1_clip.root_pos[a, :2], 0.0],
            root_quat=demo_g1_clip.root_quat[a:b],
            joint_pos=demo_g1_clip.joint_pos[a:b],
            text="demo box lift",
            source=f"{demo_g1_clip.source}[{a}:{b}]",
        )
        clip.save(out / f"clip_{i}.npz")
    return out


@pytest.fixture(scope="session")
def bank(reference_dir: Path) -> ReferenceBank:
    """The reference batch at 50 Hz."""
    return ReferenceBank.from_trajectories(load_trajectories(reference_dir), 50.0)
