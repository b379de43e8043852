"""Post-optimisation on a real G1 clip: task costs go down, joint limits hold, filters improve.

One compilation (batch 1, bucket 64) serves every test here: the optimiser's shapes do not depend
on the task.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from protos import embodiment as emb
from protos.errors import InvalidInput
from protos.metrics import joint_limit_violations
from protos.rotations import quat_to_mat_np
from protos.tasks import TaskInstance
from protos.trajectory import RobotTrajectory
from services.common.motion_features import to_start_frame
from services.prior.filters.registry import Filter, FilterContext
from services.prior.tasks import TASKS, TaskSample
from services.prior.tasks.post_optimize import TASK_TERMS, PostOptResult, post_optimize
from services.prior.tasks.screening import screen

T = 64
"""Frames of the test clip (3.2 s at 20 fps): one bucket, a short solve."""


@pytest.fixture(scope="module")
def clip(demo_g1_clip: RobotTrajectory) -> RobotTrajectory:
    """The first 3.2 s of the demo box-lifting clip at 20 fps, in its start frame."""
    c = demo_g1_clip.resample(20.0)
    c = RobotTrajectory(
        fps=c.fps, root_pos=c.root_pos[:T], root_quat=c.root_quat[:T], joint_pos=c.joint_pos[:T]
    )
    R = quat_to_mat_np(c.root_quat[0])
    yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    return to_start_frame(c, yaw, np.array([c.root_pos[0, 0], c.root_pos[0, 1], 0.0]))


@pytest.fixture(scope="module")
def samples() -> dict[str, TaskSample]:
    """Pick (table, grasp orientation) and Bimanual Pick (inter-hand distance) fitted into 64 frames,
    with the pick target where the demo's hand passes (the clip was not generated for it)."""
    pick = dataclasses.replace(
        TASKS["pick"],
        x_range_m=(0.40, 0.45),
        y_range_m=(-0.20, -0.15),
        z_m=0.85,
        contact_frames=(40, 41),
        feet=None,  # the demo clip steps; a held stance would fight the terms checked here
    )
    bimanual = dataclasses.replace(
        TASKS["bimanual_pick"], contact_frames=(30, 32), lift_delay_frames=20, feet=None
    )
    return {"pick": pick.sample(0, T), "bimanual_pick": bimanual.sample(0, T)}


@pytest.fixture(scope="module")
def results(clip: RobotTrajectory, samples: dict[str, TaskSample]) -> dict[str, PostOptResult]:
    names = list(samples)
    out = post_optimize(
        [clip] * len(names),
        [samples[n].instance for n in names],
        [TASKS[n].post_weights for n in names],
        [TASKS[n].sdf_frames for n in names],
    )
    return dict(zip(names, out, strict=True))


def test_task_costs_go_down(results: dict[str, PostOptResult]) -> None:
    pick, both = results["pick"], results["bimanual_pick"]
    for r in (pick, both):
        assert sum(r.cost_after.values()) < 0.5 * sum(r.cost_before.values())
        assert sum(r.cost_after[k] for k in TASK_TERMS) < 0.1 * sum(r.cost_before[k] for k in TASK_TERMS)
    for term in ("obstacle", "position", "orientation"):
        assert pick.cost_before[term] > 0 and pick.cost_after[term] < 0.01 * pick.cost_before[term], term
    for term in ("distance", "position"):
        assert both.cost_after[term] < 0.01 * both.cost_before[term], term


def test_joint_limits_waist_and_schedule_hold(
    clip: RobotTrajectory, samples: dict[str, TaskSample], results: dict[str, PostOptResult]
) -> None:
    g = emb.g1()
    for name, r in results.items():
        out = r.trajectory
        assert out.num_frames == clip.num_frames and out.fps == clip.fps
        assert joint_limit_violations(out.joint_pos, *g.soft_bounds()) == 0  # the gateway's soft limit
        for joint in emb.LOCKED_WAIST_JOINTS:
            np.testing.assert_array_equal(out.joint_pos[:, emb.JOINT_NAMES.index(joint)], 0.0)
        np.testing.assert_array_equal(out.hand_state, samples[name].hand_state)
        assert TaskInstance.model_validate(out.meta["task"]) == samples[name].instance
        assert out.meta["post_optimize"]["after"] == r.cost_after
        assert out.text == samples[name].text


def test_filters_improve(
    clip: RobotTrajectory, samples: dict[str, TaskSample], results: dict[str, PostOptResult]
) -> None:
    inst = samples["pick"].instance
    before = Filter("target_error")(FilterContext(clip, inst))
    after = Filter("target_error")(FilterContext(results["pick"].trajectory, inst))
    assert before.value is not None and before.value > 0.1 and after.value is not None and after.value < 0.03
    for name in ("obstacle_clearance", "wrist_orientation"):  # the demo's hand is in the table, turned
        before = Filter(name)(FilterContext(clip, inst))
        after = Filter(name)(FilterContext(results["pick"].trajectory, inst))
        assert not before.passed and after.passed, (before, after)
    inst = samples["bimanual_pick"].instance
    after = Filter("target_error")(FilterContext(results["bimanual_pick"].trajectory, inst))
    assert after.passed and after.value is not None and after.value < 0.03


def test_screen_runs_pre_filters_post_optimisation_and_filters(
    clip: RobotTrajectory, samples: dict[str, TaskSample]
) -> None:
    yawed = to_start_frame(clip, -1.0, np.zeros(3))  # turned by 1 rad: fails the root-yaw pre-filter
    out = screen([clip, yawed], [samples["bimanual_pick"]] * 2)
    kept, turned = out
    assert [v.name for v in kept.pre_verdicts] == ["root_yaw"] and kept.pre_verdicts[0].passed
    assert kept.post is not None and kept.verdicts[0].name == "target_error"
    assert kept.verdicts[0].passed
    assert not turned.pre_verdicts[0].passed and turned.post is None and not turned.kept
    assert turned.trajectory is yawed


def test_screen_uses_the_template_object_it_was_given(
    clip: RobotTrajectory, samples: dict[str, TaskSample]
) -> None:
    """A configured variant is screened with its own filters, not the registered template's."""
    from dataclasses import replace

    from services.prior.tasks.base import spec

    fitted = samples["bimanual_pick"].template
    assert fitted is not None and fitted is not TASKS["bimanual_pick"]  # the fixture's 64-frame variant
    variant = replace(fitted, filters=(spec("root_height", min_height_m=5.0),))
    sample = variant.sample(0, T)
    assert sample.template is variant
    (clip_out,) = screen([clip], [sample])
    assert [v.name for v in clip_out.verdicts] == ["root_height"] and not clip_out.kept
    (registered,) = screen([clip], [samples["bimanual_pick"]])
    assert registered.verdicts[0].name == "target_error"


def test_inputs_are_checked(clip: RobotTrajectory, samples: dict[str, TaskSample]) -> None:
    with pytest.raises(InvalidInput, match="instances"):
        post_optimize([clip], [])
    longer = TASKS["pick"].sample(0, T + 1).instance
    with pytest.raises(InvalidInput, match=r"trajectories\.0"):
        post_optimize([clip], [longer])
    with pytest.raises(InvalidInput, match="sdf_frames"):
        post_optimize([clip], [samples["pick"].instance], sdf_frames=("left_knee_link",))


def _grounded_roll_deg(t: RobotTrajectory) -> np.ndarray:
    from services.common.kinematics.keypoints import frame_poses

    feet = ("left_ankle_roll_link", "right_ankle_roll_link")
    pos, rot = frame_poses(feet, t.root_pos, t.root_quat, t.joint_pos, engine="mujoco")
    return np.degrees(np.abs(np.arcsin(rot[..., 2, 1])))[pos[..., 2] < 0.08]


def test_grounded_feet_are_levelled(clip: RobotTrajectory, samples: dict[str, TaskSample]) -> None:
    # The same clip with both ankles rolled 0.2 rad: the feet on their edges, the legs' keypoints
    # unchanged (the ankle-roll joint turns the foot about the ankle keypoint).
    q = clip.joint_pos.copy()
    for side in ("left", "right"):
        q[:, emb.JOINT_NAMES.index(f"{side}_ankle_roll_joint")] = 0.2
    rolled = dataclasses.replace(clip, joint_pos=q)
    out = post_optimize(
        [rolled], [samples["pick"].instance], [TASKS["pick"].post_weights], [TASKS["pick"].sdf_frames]
    )[0]
    before, after = _grounded_roll_deg(rolled), _grounded_roll_deg(out.trajectory)
    assert np.median(before) > 8.0
    assert np.median(after) < 3.0, f"grounded-foot roll median {np.median(after):.1f} deg"
    assert out.cost_after["foot_roll"] < 0.2 * out.cost_before["foot_roll"]
