"""Task templates: valid, reproducible constraints in the appendix's ranges; hand schedules; scenes."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from pydantic import ValidationError

from protos.embodiment import FEATURE_KEYPOINT_NAMES, FEATURE_KEYPOINTS
from protos.errors import InvalidInput
from protos.motion import MAX_FRAMES
from protos.rotations import rotation_angle_np
from protos.tasks import TASK_NAMES, KeypointTarget, Scene, SceneObject, TaskInstance
from services.prior.sampling.guidance import dense_hints
from services.prior.tasks import TASKS, TaskSample, get_task
from services.prior.tasks.geometry import elbow_wrist_length, palm_offset, rest_frame_pose

PROMPTS = {
    "pick": "a person picks an object with their right hand",
    "bimanual_pick": "a person uses both hands to pick an object from the floor",
    "drawer_open": "a person stands and pulls a drawer open with their right hand",
    "pour": "a person picks an object with the right hand and performs a pouring action with the same hand",
    "vertical_wipe": "a person wipes a vertical surface",
    "deep_squat": "a person performs squats",
    "punch": "a person punches with the right wrist",
    "step_punch": "a person steps forward and punches with the right wrist",
}
"""The appendix's "Task-specific Text Prompts" table, verbatim."""

SEEDS = range(25)


def _goal(sample: TaskSample, keypoint: str) -> tuple[int, np.ndarray]:
    (t,) = sample.instance.targets_of(keypoint)
    if sample.task == "deep_squat":  # held over a span centred on the event frame
        t_g = sample.instance.events["contact"]
        assert len(t.xyz) == 1 and t.frames == tuple(range(t.frames[0], t.frames[-1] + 1))
        assert t.frames[0] + t.frames[-1] == 2 * t_g
        return t_g, np.asarray(t.xyz[0])
    assert len(t.frames) == 1
    return t.frames[0], np.asarray(t.xyz[0])


def _within(value: float, bounds: tuple[float, float]) -> bool:
    lo, hi = sorted(bounds)
    return lo - 1e-12 <= value <= hi + 1e-12


def test_registry_names_and_prompts() -> None:
    assert tuple(TASKS) == TASK_NAMES
    assert {n: t.text for n, t in TASKS.items()} == PROMPTS
    assert get_task("pick") is TASKS["pick"]
    with pytest.raises(InvalidInput, match="unknown task 'nope'"):
        get_task("nope")


@pytest.mark.parametrize("name", TASK_NAMES)
def test_every_template_samples_valid_reproducible_constraints(name: str) -> None:
    task = TASKS[name]
    a, b, c = task.sample(7), task.sample(np.random.default_rng(7)), task.sample(8)
    assert a.instance == b.instance
    assert a.instance != c.instance
    inst = a.instance
    assert inst.task == name and inst.text == PROMPTS[name] and inst.num_frames == task.num_frames
    assert inst.targets, "every task prompts at least one keypoint"
    for t in inst.targets:
        assert t.keypoint in FEATURE_KEYPOINT_NAMES
        assert all(0 <= f < inst.num_frames for f in t.frames)
        assert np.isfinite(t.positions()).all()
    _, mask = dense_hints(list(a.constraints), inst.num_frames)
    assert int(mask.sum()) == len({(t.keypoint, f) for t in inst.targets for f in t.frames})
    assert a.hand_state.shape == (inst.num_frames, 2)
    assert TaskInstance.model_validate_json(inst.model_dump_json()) == inst
    assert 0 <= inst.events["contact"] < inst.num_frames


@pytest.mark.parametrize("name", TASK_NAMES)
def test_clip_length_is_checked(name: str) -> None:
    task = TASKS[name]
    short = task.sample(0, task.min_num_frames)
    assert short.num_frames == task.min_num_frames
    with pytest.raises(InvalidInput, match="num_frames"):
        task.sample(0, task.min_num_frames - 1)
    with pytest.raises(InvalidInput, match="num_frames"):
        task.sample(0, MAX_FRAMES + 1)


@pytest.mark.parametrize("name", ["pick", "pour"])
def test_pick_and_pour_ranges_elbow_knees_and_table(name: str) -> None:
    task = TASKS[name]
    length = elbow_wrist_length()
    assert 0.15 < length < 0.22  # Menagerie G1 forearm: 0.184 m
    for seed in SEEDS:
        s = task.sample(seed)
        t_c, p = _goal(s, "right_wrist")
        assert _within(t_c, task.contact_frames)
        assert _within(p[0], task.x_range_m) and _within(p[1], task.y_range_m) and p[2] == task.z_m
        (elbow,) = s.instance.targets_of("right_elbow", ("shaping",))
        assert elbow.frames == (t_c,)
        theta = math.pi / 4
        np.testing.assert_allclose(
            elbow.xyz[0], [p[0] - length * math.cos(theta), p[1], p[2] - length * math.sin(theta)]
        )
        for knee, y in (("right_knee", -0.13), ("left_knee", 0.13)):
            (k,) = s.instance.targets_of(knee, ("shaping",))
            assert k.frames == tuple(range(s.num_frames))
            assert np.abs(np.asarray(k.xyz[0]) - [-0.02, y, 0.35]).max() < 5 * 0.01
        scene = s.instance.scene
        obj, table = scene.object(scene.manipulated), scene.object("table")
        np.testing.assert_allclose(obj.pos, p + palm_offset("right"))  # level grasp: palm at the object
        assert obj.pos[2] - obj.size[2] / 2 == pytest.approx(table.size[2])  # it sits on the table
        assert scene.obstacles() == (table,)
        assert table.sdf(p) >= 0.03  # the wrist target clears the table by the filters' beta
    assert TASKS["pick"].x_range_m == (0.2, 0.4) and TASKS["pick"].y_range_m == (-0.22, 0.12)
    assert TASKS["pour"].y_range_m == (-0.10, 0.10) and TASKS["pour"].contact_frames == (40, 42)


def test_pour_rolls_the_wrist_after_the_grasp() -> None:
    task = TASKS["pour"]
    s = task.sample(3)
    t_c, pour = s.instance.events["contact"], s.instance.events["pour"]
    assert pour == t_c + task.pour_delay_frames
    goal, hold, roll = s.instance.orientations
    assert goal.frames == (t_c,) and goal.role == "goal"
    assert hold.frames == tuple(range(t_c + 1, pour)) and roll.frames == tuple(range(pour, s.num_frames))
    angle = rotation_angle_np(goal.rotations()[0], roll.rotations()[0])
    assert angle == pytest.approx(task.pour_angle_rad)


def test_drawer_trajectory_is_piecewise_linear_and_continuous() -> None:
    task = TASKS["drawer_open"]
    p_init, _ = rest_frame_pose("right_wrist_yaw_link")
    for seed in SEEDS:
        s = task.sample(seed)
        T = s.num_frames
        t_g, p = _goal(s, "right_wrist")
        assert _within(t_g, (35, 40))
        assert _within(p[0], (0.3, 0.5)) and _within(p[1], (-0.30, -0.20)) and _within(p[2], (0.75, 0.82))
        wrist = {}
        for t in s.instance.targets:
            if t.keypoint == "right_wrist":
                wrist.update(zip(t.frames, t.positions(), strict=True))
        assert sorted(wrist) == list(range(T)), "the wrist is prompted on every frame, once"
        path = np.stack([wrist[f] for f in range(T)])
        np.testing.assert_allclose(path[0], p_init)
        np.testing.assert_allclose(path[t_g], p)
        np.testing.assert_allclose(path[-1], p + np.array([-0.2, 0.0, 0.0]))
        assert np.linalg.norm(np.diff(path, axis=0), axis=1).max() < 0.05
        handle = s.instance.scene.object("handle")
        np.testing.assert_allclose(handle.pos, p + palm_offset("right"))
        drawer = s.instance.scene.object("drawer")
        assert drawer.slide is not None and drawer.slide.axis == (-1.0, 0.0, 0.0)
        assert [o.name for o in s.instance.scene.obstacles()] == ["cabinet"]
        (knee,) = s.instance.targets_of("right_knee", ("shaping",))
        assert np.abs(np.asarray(knee.xyz[0]) - [-0.02, -0.13, 0.35]).max() < 0.05


def test_vertical_wipe_is_free_before_t_g_then_a_line_on_the_wall() -> None:
    task = TASKS["vertical_wipe"]
    for seed in SEEDS:
        s = task.sample(seed)
        t_g, start = _goal(s, "right_wrist")
        (line,) = s.instance.targets_of("right_wrist", ("path",))
        assert line.frames == tuple(range(t_g + 1, s.num_frames))
        end = line.positions()[-1]
        np.testing.assert_allclose(end[:2], start[:2])
        assert _within(start[2] - end[2], task.stroke_range_m)
        wall = s.instance.scene.object("wall")
        assert wall.sdf(start) == pytest.approx(task.wall_standoff_m)


@pytest.mark.parametrize(
    ("name", "keypoint", "ranges", "frames"),
    [
        ("deep_squat", "pelvis", ((-0.15, -0.05), (-0.04, 0.04), (0.35, 0.45)), (50, 70)),
        ("punch", "right_wrist", ((0.45, 0.55), (-0.2, 0.1), (0.95, 1.1)), (90, 120)),
        ("step_punch", "right_wrist", ((0.95, 1.05), (-0.2, 0.1), (0.95, 1.1)), (110, 140)),
    ],
)
def test_single_goal_tasks_ranges(name: str, keypoint: str, ranges: tuple, frames: tuple[int, int]) -> None:
    for seed in SEEDS:
        s = TASKS[name].sample(seed)
        t, p = _goal(s, keypoint)
        assert _within(t, frames)
        assert all(_within(v, r) for v, r in zip(p, ranges, strict=True))
        if name != "deep_squat":
            target = s.instance.scene.object("target")
            assert target.pos == tuple(p) and not target.collides
            assert s.instance.scene.obstacles() == ()


def test_deep_squat_goes_down_smoothly_holds_and_rises_leaning_forward() -> None:
    task = TASKS["deep_squat"]
    stand = rest_frame_pose(dict(FEATURE_KEYPOINTS)["pelvis"])[0]
    for seed in SEEDS:
        s = task.sample(seed)
        t_g, p = _goal(s, "pelvis")
        (goal,) = s.instance.targets_of("pelvis")
        assert len(goal.frames) == 2 * round(task.hold_s * 20) + 1  # 1 s held at p
        (path,) = s.instance.targets_of("pelvis", ("path",))
        assert set(path.frames) | set(goal.frames) == set(range(s.num_frames))  # every frame prompted
        z = np.zeros(s.num_frames)
        z[list(goal.frames)] = p[2]
        z[list(path.frames)] = path.positions()[:, 2]
        assert z[0] == pytest.approx(stand[2]) and z[-1] == pytest.approx(stand[2])
        accel = np.abs(np.diff(z, 2)) * 20**2
        assert accel.max() < 0.1 * 9.81  # a single-frame goal asks for 3-5 g
        (neck,) = s.instance.targets_of("neck", ("path",))
        lean = neck.positions()[t_g, 0] - p[0]
        assert lean > 0.15  # the trunk leans forward over the feet at the bottom
    flat = dataclasses.replace(task, hold_s=0.0, descent_s=0.0).sample(0)
    prompted = [(t.keypoint, len(t.frames)) for t in flat.instance.targets if t.role != "stance"]
    assert prompted == [("pelvis", 1)]


def test_bimanual_pick_grips_the_box_sides_and_lifts() -> None:
    task = TASKS["bimanual_pick"]
    for seed in SEEDS:
        s = task.sample(seed)
        box = s.instance.scene.object("box")
        assert box.movable and s.instance.scene.manipulated == "box" and box.pos[2] == box.size[2] / 2
        t_c, left = _goal(s, "left_wrist")
        t_c2, right = _goal(s, "right_wrist")
        assert t_c == t_c2 == s.instance.events["contact"]
        assert left[1] - right[1] == pytest.approx(box.size[1])
        (dist,) = s.instance.distances
        assert dist.distance_m == box.size[1] and dist.frames[0] == t_c
        lift = s.instance.events["lift"]
        for kp in ("left_wrist", "right_wrist"):
            (up,) = s.instance.targets_of(kp, ("path",))
            assert up.frames == (lift,) and up.xyz[0][2] == task.lift_height_m
    assert [f.name for f in task.pre_filters] == ["root_yaw"]


@pytest.mark.parametrize("name", TASK_NAMES)
def test_hand_schedule_follows_the_contact_rule(name: str) -> None:
    s = TASKS[name].sample(11)
    hands, t_c, T = s.hand_state, s.instance.events["contact"], s.num_frames
    closed_after_contact = np.r_[np.zeros(t_c), np.ones(T - t_c)]
    if name in ("pick", "pour", "drawer_open"):
        np.testing.assert_array_equal(hands[:, 1], closed_after_contact)
        np.testing.assert_array_equal(hands[:, 0], 0.0)
    elif name == "bimanual_pick":
        np.testing.assert_array_equal(hands, np.stack([closed_after_contact] * 2, 1))
    elif name in ("punch", "step_punch"):
        np.testing.assert_array_equal(hands, np.stack([np.zeros(T), np.ones(T)], 1))
    else:
        np.testing.assert_array_equal(hands, 0.0)


def test_scenes_hold_the_objects_the_trainer_needs() -> None:
    roles = {n: sorted(o.role for o in TASKS[n].sample(0).instance.scene.objects) for n in TASK_NAMES}
    assert roles == {
        "pick": ["cube", "table"],
        "bimanual_pick": ["box"],
        "drawer_open": ["cabinet", "drawer", "handle"],
        "pour": ["cup", "table"],
        "vertical_wipe": ["wall"],
        "deep_squat": [],
        "punch": ["target"],
        "step_punch": ["target"],
    }


def test_variants_are_config_replacements() -> None:
    narrow = dataclasses.replace(TASKS["pick"], x_range_m=(0.3, 0.3), contact_frames=(45, 45))
    t, p = _goal(narrow.sample(0), "right_wrist")
    assert t == 45 and p[0] == pytest.approx(0.3)


def test_instance_schema_rejects_bad_targets() -> None:
    with pytest.raises(ValidationError, match="unknown keypoint"):
        KeypointTarget(keypoint="right_hand", frames=(0,), xyz=((0.0, 0.0, 0.0),))
    with pytest.raises(ValidationError, match="finite"):
        KeypointTarget(keypoint="pelvis", frames=(0,), xyz=((math.nan, 0.0, 0.0),))
    target = KeypointTarget(keypoint="pelvis", frames=(5,), xyz=((0.0, 0.0, 0.5),))
    with pytest.raises(ValidationError, match="outside the clip"):
        TaskInstance(task="deep_squat", text="", num_frames=5, targets=(target,))
    box = SceneObject(name="a", role="box", size=(1.0, 1.0, 1.0), pos=(0.0, 0.0, 0.5))
    with pytest.raises(ValidationError, match="unique"):
        Scene(objects=(box, box))
    with pytest.raises(ValidationError, match="> 0"):
        SceneObject(name="b", role="box", size=(0.0, 1.0, 1.0), pos=(0.0, 0.0, 0.0))


def test_stationary_templates_hold_the_feet_at_the_nominal_stance() -> None:
    """Feet targets on every frame for stationary tasks; Step & Punch steps, so it has none."""
    from services.prior.tasks.geometry import nominal_feet

    feet = nominal_feet()
    assert feet["left_foot"][1] > 0.05 and feet["right_foot"][1] < -0.05  # left is +y
    for name, template in TASKS.items():
        s = template.sample(1)
        held = {t.keypoint: t for t in s.instance.targets if t.keypoint in feet}
        if name == "step_punch":
            assert held == {}
            continue
        assert set(held) == {"left_foot", "right_foot"}, name
        for k, t in held.items():
            assert t.role == "stance" and t.frames == tuple(range(s.num_frames)) and t.xyz == (feet[k],)
    # the held feet are where the G1 stands: the lowest sole point on the floor, x and y as at rest
    from protos.embodiment import FEATURE_KEYPOINTS, FOOT_SOLE_POINTS

    for name in feet:
        pos, rot = rest_frame_pose(dict(FEATURE_KEYPOINTS)[name])
        lowest = min(float((rot @ np.array(p))[2]) for p in FOOT_SOLE_POINTS.values())
        assert feet[name][2] + lowest == pytest.approx(0.0, abs=1e-9)
        assert feet[name][:2] == pytest.approx(tuple(pos[:2]))
