"""Screen generated clips for their tasks: pre-filters, post-optimisation, filters (appendix order).

``screen`` is what a prior batch job runs after F_post: each clip is judged by its template's
``pre_filters`` (Bimanual Pick's root yaw), the survivors are post-optimised with the template's
weights, and the results are judged by its ``filters``. The template is the registered one of the
sample's task name (``TASKS[sample.task]``). Nothing here knows about HTTP.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from protos.errors import InvalidInput
from protos.tasks import FilterSpec
from protos.trajectory import RobotTrajectory
from services.prior.filters.registry import FilterContext, FilterVerdict, all_passed, run_filters
from services.prior.tasks import get_task
from services.prior.tasks.base import TaskSample, TaskTemplate
from services.prior.tasks.post_optimize import PostOptConfig, PostOptResult, post_optimize

__all__ = ["ScreenedClip", "screen"]


@dataclass(frozen=True)
class ScreenedClip:
    """One clip after screening."""

    trajectory: RobotTrajectory
    """The post-optimised trajectory, or the input when a pre-filter rejected it."""
    sample: TaskSample
    """The task sample it was generated for."""
    pre_verdicts: tuple[FilterVerdict, ...]
    """Verdicts of the pre-filters."""
    verdicts: tuple[FilterVerdict, ...]
    """Verdicts of the filters after post-optimisation (empty when a pre-filter rejected it)."""
    post: PostOptResult | None
    """The post-optimisation's costs (None when it did not run)."""

    @property
    def kept(self) -> bool:
        """Whether the clip passed every filter."""
        return all_passed(self.pre_verdicts) and self.post is not None and all_passed(self.verdicts)


def screen(
    trajectories: Sequence[RobotTrajectory],
    samples: Sequence[TaskSample],
    config: PostOptConfig | None = None,
    filters: Sequence[FilterSpec] | None = None,
) -> list[ScreenedClip]:
    """Pre-filter, post-optimise and filter clips generated for task samples.

    Args:
        trajectories: (B,) F_post trajectories (start frame, 20 fps), one per sample.
        samples: (B,) the samples they were generated for.
        config: Post-optimisation settings.
        filters: Filters to run instead of each template's ``filters`` (pre-filters stay).

    Returns:
        One ``ScreenedClip`` per input, in order.
    """
    if len(trajectories) != len(samples):
        raise InvalidInput(
            "samples", f"expected {len(trajectories)} (one per trajectory), got {len(samples)}"
        )

    def template(s: TaskSample) -> TaskTemplate:
        return s.template if s.template is not None else get_task(s.task)

    pre = [
        tuple(run_filters(template(s).pre_filters, FilterContext(t, s.instance)))
        for t, s in zip(trajectories, samples, strict=True)
    ]
    post: dict[int, PostOptResult] = {}
    groups: dict[int, list[int]] = {}  # one post-optimisation per template object
    for i, s in enumerate(samples):
        if all_passed(pre[i]):
            groups.setdefault(id(template(s)), []).append(i)
    for rows in groups.values():
        chosen = template(samples[rows[0]])
        results = post_optimize(
            [trajectories[i] for i in rows],
            [samples[i].instance for i in rows],
            chosen.post_weights,
            chosen.sdf_frames,
            config,
        )
        post.update(zip(rows, results, strict=True))
    out = []
    for i, (traj, s) in enumerate(zip(trajectories, samples, strict=True)):
        if i not in post:
            out.append(ScreenedClip(traj, s, pre[i], (), None))
            continue
        specs = template(s).filters if filters is None else filters
        verdicts = tuple(run_filters(specs, FilterContext(post[i].trajectory, s.instance)))
        out.append(ScreenedClip(post[i].trajectory, s, pre[i], verdicts, post[i]))
    return out
