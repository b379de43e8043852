"""``dreamctl demo`` settings: one typed config per preset (what each stage asks the services for)."""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["PRESETS", "DemoConfig", "demo_sources"]


def demo_sources() -> list[dict[str, object]]:
    """The demo data as retarget sources (``docs/api.md``): OMOMO clips, climbing mocap, G1 clips."""
    return [
        {"format": "intermimic", "path": "demo/omomo/*.pt"},
        {"format": "mocap53", "path": "demo/climb/*/*.npy"},
        {"format": "g1", "path": "demo/g1/whole_body_tracking/*.npz"},
    ]


@dataclass(frozen=True, kw_only=True)
class DemoConfig:
    """What one demo run asks of the services.

    The default preset fits a 2-core CPU in about 30 minutes: the prior trains for 1200 steps
    (``demo`` preset), the Punch batch needs 10 accepted trajectories, PPO runs 256 envs for
    ``rl_iterations`` with every episode started 0.6–1.5 s before the punch (the part of the
    clip the task is scored on; the budget is ~1 % of the paper's samples), then 100 randomised
    evaluation episodes and the policy on the sim robot through the gateway.
    """

    task: str = "punch"
    """Trainer task and prior task template."""
    prior_preset: str = "demo"
    """Prior training preset (``services.prior.training.loop`` presets)."""
    prior_steps: int | None = None
    """Prior training steps (None: the preset's)."""
    batch_count: int = 10
    """Accepted reference trajectories wanted."""
    batch_max_samples: int = 160
    """Sample budget of the batch."""
    batch_filters: list[dict[str, object]] | None = None
    """Post-filters of the batch (None: the task template's)."""
    rl_iterations: int = 300
    """PPO iterations."""
    rl_num_envs: int = 256
    """Parallel environments."""
    goal_focus: float | None = None
    """Fraction of episodes started shortly before t_g (None: the trainer's default, 0 — starts
    are failure-adaptive over the whole clip)."""
    goal_lead_s: tuple[float, float] | None = None
    """Lead of those starts, s (None: the trainer's default)."""
    eval_envs: int = 100
    """Evaluation episodes (the paper's table uses 100)."""
    eval_start_lead_s: float | None = None
    """Evaluation episodes start this long before t_g (None: from the clip's first frame, as the
    paper's table)."""
    robot_extra_s: float = 5.0
    """Seconds the sim robot is watched after the skill's clock ends (stays upright?)."""
    seed: int = 0
    """Seed of the batch, the training and the evaluation."""
    gif_fps: float = 12.5
    """Frame rate of the reference and sim robot GIFs (software GL renders ~2 frames/s here)."""
    gif_size: tuple[int, int] = (320, 240)
    """(width, height) of the reference GIF."""
    sources: list[dict[str, object]] = field(default_factory=demo_sources)
    """Retarget sources of the dataset."""
    dataset_options: dict[str, object] = field(default_factory=dict)
    """``options`` of the dataset build request."""


PRESETS: dict[str, DemoConfig] = {
    "default": DemoConfig(),
    "smoke": DemoConfig(
        prior_preset="tiny",
        prior_steps=30,
        batch_count=1,
        batch_max_samples=8,
        batch_filters=[],
        rl_iterations=2,
        rl_num_envs=8,
        eval_envs=2,
        robot_extra_s=0.2,
        gif_fps=5.0,
        gif_size=(160, 120),
        sources=[{"format": "g1", "path": "demo/g1/whole_body_tracking/sub3_largebox_003_mj.npz"}],
    ),
}
"""``default``: the README's demo; ``smoke``: every stage on minimal sizes (tests, a quick look)."""
