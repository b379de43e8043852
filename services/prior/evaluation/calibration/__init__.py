"""Prompt calibration vs pre-retargeting (paper §"Inference-Time Prompt Calibration vs. Pre-retargeting").

The baseline keeps a *human-space* motion model and calibrates the prompt instead of retargeting
the data first: for each task prompt (robot-space constraints in the start frame, from a task
template) and each scale factor f of a grid, the human model is sampled with every constraint
multiplied by f; each candidate human clip is retargeted to the G1 with the shared solver
(``services.common.kinematics.retarget``: the 13 correspondences, the retarget service's weights,
the fixed human → robot scale of the training subjects); the candidate whose robot keypoints (FK)
are closest to the robot-space constraints is kept and screened by the task's post-optimisation
and filters (``services.prior.tasks.screening.screen``). The comparison is our robot-space prior on
the same prompts and seeds (fast preset, F_post, the same screening).

The human model is the prior's model and training loop unchanged, trained on the source human
keypoints of a robot-space dataset (``protos.robot_dataset`` ``source_keypoints``) encoded by
``services.common.motion_features.encode_human_features`` with their own mean/std. Its checkpoint
directory holds ``human_space.json`` (dataset, retarget scale) beside the usual files.

Metrics per method (docs/prior.md): FID of the kept trajectories' robot features against every
window of the dataset (the robot-space evaluator, ``services.prior.evaluation.embedding``), Control L2 (m,
robot keypoints by FK vs the constraints, before post-optimisation), valid-trajectory % (kept
trajectories passing every filter), samples drawn per valid trajectory, and wall time.
"""

from __future__ import annotations

from services.prior.evaluation.calibration.data import (
    HUMAN_META,
    HumanData,
    load_human_data,
    read_human_meta,
    train_human_model,
)
from services.prior.evaluation.calibration.method import (
    SCALE_GRID,
    CalibConfig,
    control_l2,
    default_scales,
    retarget_human,
    robot_keypoints,
)
from services.prior.evaluation.calibration.report import (
    REPORT_SCHEMA,
    report_markdown,
    run_baseline,
    run_files,
)

__all__ = [
    "HUMAN_META",
    "REPORT_SCHEMA",
    "SCALE_GRID",
    "CalibConfig",
    "HumanData",
    "control_l2",
    "default_scales",
    "load_human_data",
    "read_human_meta",
    "report_markdown",
    "retarget_human",
    "robot_keypoints",
    "run_baseline",
    "run_files",
    "train_human_model",
]
