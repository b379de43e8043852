"""The env: rsl-rl VecEnv contract, the autonomous formulation, observations identical to the
gateway's, rewards per policy step, episodes through the clip's end, hand welds."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace

import numpy as np
import pytest
import torch
from rsl_rl.env import VecEnv

from protos.embodiment import DOF27_JOINT_INDICES, JOINT_NAMES, g1
from protos.errors import InvalidInput
from protos.policy import AUTONOMOUS_OBSERVATION, REFERENCE_TERMS
from protos.robot import StateMsg
from services.robot_gateway.observations import ObservationBuilder
from services.trainer.env import EnvConfig, G1TrackingEnv
from services.trainer.export import policy_metadata
from services.trainer.references import ReferenceBank
from services.trainer.scene import KEY_BODIES
from services.trainer.tasks import TASKS, make_task


def test_vecenv_contract(bank: ReferenceBank) -> None:
    env = G1TrackingEnv(make_task("punch"), bank, 4, EnvConfig())
    try:
        assert isinstance(env, VecEnv) and env.num_actions == 29
        obs = env.get_observations()
        dim = sum(t.size for t in AUTONOMOUS_OBSERVATION)
        assert set(obs.keys()) == {"policy", "critic"} and obs["policy"].shape == (4, dim) and dim == 105
        assert obs["critic"].shape[1] == dim + sum(t.size for t in env.task.critic)
        obs, rew, done, extras = env.step(torch.zeros(4, 29))
        assert rew.shape == (4,) and done.shape == (4,) and done.dtype == torch.bool
        assert extras["time_outs"].shape == (4,)
        assert all(k.startswith("/") for k in extras["log"])
        assert torch.isfinite(obs["policy"]).all() and torch.isfinite(rew).all()
    finally:
        env.close()


def test_every_task_steps(bank: ReferenceBank) -> None:
    for name in TASKS:
        env = G1TrackingEnv(make_task(name), bank, 2, EnvConfig())
        try:
            for _ in range(3):
                _, rew, _, _ = env.step(torch.zeros(2, 29))
            assert torch.isfinite(rew).all(), name
        finally:
            env.close()
    with pytest.raises(InvalidInput, match="task"):
        make_task("juggle")


def test_observation_is_the_gateways(bank: ReferenceBank) -> None:
    """The env's noiseless policy observation equals the gateway's builder on the same state."""
    env = G1TrackingEnv(make_task("punch"), bank, 3, EnvConfig(randomize=False, mode="tracking"))
    try:
        env.step(torch.randn(3, 29) * 0.3)
        obs = env.get_observations()["policy"].numpy()
        src = env.sources()
        meta = policy_metadata(env.task, env.env_cfg, bank)
        for i in range(3):
            clip = bank.motions[int(env.clip[i])]
            builder = ObservationBuilder(meta, clip)
            builder.frame = int(env.frame[i])
            state = StateMsg(
                q=src.q[i],
                dq=src.dq[i],
                imu_quat=src.imu_quat[i],
                gyro=src.gyro[i],
                hand_state=src.hand_state[i],
                object_pose=src.object_pose[i],
            )
            np.testing.assert_allclose(builder.build(state, src.last_action[i]), obs[i], rtol=1e-5, atol=1e-5)
    finally:
        env.close()


def test_closed_hand_near_object_attaches_and_open_releases(bank: ReferenceBank) -> None:
    env = G1TrackingEnv(make_task("pick"), bank, 1, EnvConfig(randomize=False))
    try:
        act = torch.zeros(1, 29)
        env.step(act)
        sc = env.scene
        cube = env._qpos0 + sc.free_qpos_of["cube"]
        hand = env.sensors[0, sc.hand_pos[1]]
        env.state[0, cube : cube + 3] = hand  # put the cube in the right hand
        act[0, 28] = 1.0  # close the right hand
        for _ in range(6):
            env.step(act)
        assert env.attached[0, 1] >= 0
        offset = env.sensors[0, sc.hand_pos[1]] - env.state[0, cube : cube + 3]
        for _ in range(10):
            env.step(act)
        moved = env.sensors[0, sc.hand_pos[1]] - env.state[0, cube : cube + 3]
        assert env.episodes_done[0] == 0 and env.attached[0, 1] >= 0
        # welded: the cube keeps its distance to the hand (sensors lag one physics step)
        assert abs(np.linalg.norm(moved) - np.linalg.norm(offset)) < 0.01
        act[0, 28] = -1.0
        for _ in range(6):
            env.step(act)
        assert env.attached[0, 1] == -1
    finally:
        env.close()


def test_pd_gains_are_the_embodiments(bank: ReferenceBank) -> None:
    env = G1TrackingEnv(make_task("none"), bank, 1, EnvConfig())
    try:
        m, driven = env.scene.model, list(DOF27_JOINT_INDICES)
        act = env.scene.actuator
        np.testing.assert_allclose(m.actuator_gainprm[act[driven], 0], g1().kp[driven])
        np.testing.assert_allclose(-m.actuator_biasprm[act[driven], 2], g1().kd[driven])
        locked = np.setdiff1d(np.arange(len(act)), driven)  # the waist lock holds these
        np.testing.assert_array_equal(m.actuator_gainprm[act[locked], 0], 0.0)
        assert env.env_cfg.decimation == 4
    finally:
        env.close()


def test_a_prior_instance_places_and_sizes_the_scene(bank: ReferenceBank) -> None:
    from protos.tasks import HandSchedule, KeypointTarget, Scene, SceneObject, TaskInstance
    from protos.trajectory import RobotTrajectory
    from services.trainer.export import reference_trajectory

    table = SceneObject(name="table", role="table", size=(0.5, 0.8, 0.70), pos=(0.55, -0.1, 0.35))
    cube = SceneObject(
        name="cube", role="cube", size=(0.06, 0.06, 0.06), pos=(0.33, -0.1, 0.73), movable=True
    )
    instance = TaskInstance(
        task="pick",
        text="a person picks up a cube",
        num_frames=100,
        targets=(
            KeypointTarget(keypoint="right_wrist", frames=(40,), xyz=((0.33, -0.1, 0.73),), role="goal"),
        ),
        hands=HandSchedule(),
        scene=Scene(objects=(cube, table), manipulated="cube"),
        events={"contact": 40},
    )
    clip = reference_trajectory(bank.motions[0])
    clip = RobotTrajectory(
        fps=clip.fps,
        root_pos=clip.root_pos,
        root_quat=clip.root_quat,
        joint_pos=clip.joint_pos,
        meta={"task": instance.model_dump(mode="json")},
    )
    one = ReferenceBank.from_trajectories([clip], 50.0)
    env = G1TrackingEnv(make_task("pick"), one, 2, EnvConfig(randomize=False))
    try:
        sc = env.scene
        g = int(sc.model.body_geomadr[sc.object_body_of["table"]])
        np.testing.assert_allclose(env.models[0].geom_size[g], [0.25, 0.4, 0.35])
        m = sc.mocap_of["table"]
        np.testing.assert_allclose(
            env.control[0, env._mocap_pos0 + 3 * m : env._mocap_pos0 + 3 * m + 2], [0.55, -0.1]
        )
        assert env.goal_frame[0] == 100  # contact frame 40 at 20 fps -> 2 s at 50 Hz
        np.testing.assert_allclose(env.target_pos[0][2], 0.73)
    finally:
        env.close()


def test_residual_actions_offset_the_reference_and_targets_stay_in_range(bank: ReferenceBank) -> None:
    cfg = EnvConfig(
        randomize=False,
        adaptive_sampling=False,
        mode="tracking",
        target_limit_factor=1.0,
        target_speed_factor=None,
    )
    env = G1TrackingEnv(make_task("none"), bank, 2, cfg)
    try:
        nxt = bank.joint_pos[env._ref_index(1)]
        env.step(torch.zeros(2, 29))
        idx = env.action_idx
        np.testing.assert_allclose(env._last_target[:, idx], nxt[:, idx])
        env.step(torch.full((2, 29), 90.0))  # far beyond every joint's range
        assert (env._last_target <= g1().pos_upper + 1e-12).all()
        assert (env._last_target >= g1().pos_lower - 1e-12).all()
    finally:
        env.close()
    autonomous = EnvConfig(randomize=False, target_speed_factor=None)
    env = G1TrackingEnv(make_task("none"), bank, 1, autonomous)
    try:
        env.step(torch.zeros(1, 29))
        np.testing.assert_allclose(env._last_target[0], env.default_pos)
        assert env.env_cfg.action_offset == "default_pose"
    finally:
        env.close()


def test_goal_focused_starts_lead_t_g(bank: ReferenceBank) -> None:
    cfg = EnvConfig(goal_focus=1.0, goal_lead_s=(0.7, 1.5))
    env = G1TrackingEnv(make_task("punch"), bank, 64, cfg, seed=3)
    try:
        lead = env._clip_goal[env.clip] - env.start_frame
        assert (env._clip_goal > 0).all()
        assert lead.min() >= 35 and lead.max() <= 75
        bins = env.start_bin
        assert (env.sampler.bin_clip[bins] == env.clip).all()
        assert (env.sampler.bin_start[bins] <= env.start_frame).all()
    finally:
        env.close()


def test_autonomous_policy_sees_no_reference_and_exports_a_task_interface(bank: ReferenceBank) -> None:
    env = G1TrackingEnv(make_task("punch"), bank, 2, EnvConfig(randomize=False))
    try:
        assert env.sources().reference is None
        meta = policy_metadata(env.task, env.env_cfg, bank)
        assert meta.autonomous and not {t.name for t in meta.observation} & REFERENCE_TERMS
        spec = meta.task_command
        assert spec is not None and spec.target_object == "target"
        assert spec.episode_s == pytest.approx((bank.clip_len[0] - 1) / 50.0, abs=0.5)
        lo, hi = np.array(spec.target_lower), np.array(spec.target_upper)
        assert (hi - lo >= 2 * env.task.domain.object_pos_m - 1e-9).all()
        assert ((env.target_pos >= lo - 1e-9) & (env.target_pos <= hi + 1e-9)).all()
    finally:
        env.close()


def test_rewards_are_rates_times_the_step_and_not_clamped(bank: ReferenceBank) -> None:
    env = G1TrackingEnv(make_task("punch"), bank, 4, EnvConfig(randomize=False))
    try:
        _, rew, _, extras = env.step(torch.randn(4, 29) * 3.0)
        parts = {k.removeprefix("/reward/"): v for k, v in extras["log"].items() if k.startswith("/reward/")}
        assert set(parts) == {t.name for t in env.reward_terms}
        assert float(rew.mean()) == pytest.approx(sum(float(v) for v in parts.values()), rel=1e-5, abs=1e-9)
        assert float(parts["alive"]) == pytest.approx(1.0 * env.dt)  # nobody fell on the first step
        env.state[0, env._qpos0 + 2] = 0.2  # pelvis on the floor: a termination, penalised
        _, rew, done, extras = env.step(torch.zeros(4, 29))
        assert bool(done[0]) and not bool(extras["time_outs"][0])
        assert float(rew[0]) < -3.0  # −200 · dt, not clamped at 0
    finally:
        env.close()


def test_episodes_run_through_the_clip_end_and_the_hold(bank: ReferenceBank) -> None:
    cfg = EnvConfig(randomize=False, adaptive_sampling=False)
    env = G1TrackingEnv(replace(make_task("none"), terminations=()), bank, 1, cfg)  # zero actions fall
    try:
        n = int(bank.clip_len[env.clip[0]])
        env.frame[0] = n - 3
        env.episode_length_buf[0] = n - 3
        phases, outs = [], []
        for _ in range(env.hold_frames + 2):
            _, _, done, extras = env.step(torch.zeros(1, 29))
            phases.append(float(env.view().phase[0]) if not bool(done[0]) else 1.0)
            outs.append((bool(done[0]), bool(extras["time_outs"][0])))
            if bool(done[0]):
                break
        assert env.hold_frames == 50
        assert outs[-1] == (True, True) and len(outs) == env.hold_frames + 2  # time-out after the hold
        assert phases[0] == pytest.approx((n - 2) / (n - 1)) and all(p == 1.0 for p in phases[1:])
    finally:
        env.close()


def test_a_failure_is_charged_to_the_bin_where_it_happened(bank: ReferenceBank) -> None:
    env = G1TrackingEnv(make_task("none"), bank, 1, EnvConfig(randomize=False), seed=1)
    try:
        env.clip[0], env.frame[0], env.start_frame[0] = 0, 130, 5
        env.start_bin[0] = env.sampler.bin_of(np.array([0]), np.array([5]))[0]
        env.state[0, env._qpos0 + 2] = 0.2
        before = env.sampler.fail.copy()
        env.step(torch.zeros(1, 29))
        grew = np.flatnonzero(env.sampler.fail > before)
        failed_bin = env.sampler.bin_of(np.array([0]), np.array([131]))[0]
        assert (failed_bin in grew and env.start_bin[0] != failed_bin) or failed_bin in grew
        assert env.sampler.bin_of(np.array([0]), np.array([5]))[0] not in grew
    finally:
        env.close()


def test_autonomous_observation_is_the_gateways(bank: ReferenceBank) -> None:
    """The paper's policy input: the env's noiseless observation = the gateway's builder (clock too)."""
    env = G1TrackingEnv(make_task("punch"), bank, 3, EnvConfig(randomize=False))
    try:
        for _ in range(4):
            env.step(torch.randn(3, 29) * 0.3)
        obs = env.get_observations()["policy"].numpy()
        src = env.sources()
        meta = policy_metadata(env.task, env.env_cfg, bank)
        assert meta.task_command is not None
        for i in range(3):
            clip_s = (int(bank.clip_len[env.clip[i]]) - 1) / 50.0
            spec = meta.task_command.model_copy(update={"episode_s": clip_s})
            builder = ObservationBuilder(meta.model_copy(update={"task_command": spec}))
            builder.frame = int(env.frame[i])  # the clock of an episode started at frame 0
            state = StateMsg(
                q=src.q[i],
                dq=src.dq[i],
                imu_quat=src.imu_quat[i],
                gyro=src.gyro[i],
                hand_state=src.hand_state[i],
                object_pose=src.object_pose[i],
            )
            np.testing.assert_allclose(builder.build(state, src.last_action[i]), obs[i], rtol=1e-5, atol=1e-5)
    finally:
        env.close()


def test_push_curriculum_ramps_and_the_evaluation_pushes_fully(bank: ReferenceBank) -> None:
    """Pushes grow from 0 to the task's velocity over ``push_ramp_steps``; 0 = full at once."""
    task = make_task("punch")
    env = G1TrackingEnv(task, bank, 8, EnvConfig(push_ramp_steps=100))
    try:
        assert env.push_scale() == 0.0
        env.push_timer[:] = 0.0  # every env is due now: a push of velocity 0 changes nothing
        before = env.state[:, env._qvel0 : env._qvel0 + 2].copy()
        env._push()
        assert np.array_equal(env.state[:, env._qvel0 : env._qvel0 + 2], before)
        for _ in range(50):
            env.step(torch.zeros(8, 29))
        assert env.push_scale() == pytest.approx(0.5)
        env.curriculum_step = 10_000
        assert env.push_scale() == 1.0
        env.push_timer[:] = 0.0
        before = env.state[:, env._qvel0 : env._qvel0 + 2].copy()
        env._push()
        kick = env.state[:, env._qvel0 : env._qvel0 + 2] - before
        assert np.abs(kick).max() > 0.05 and np.abs(kick).max() <= task.domain.push_velocity
    finally:
        env.close()
    full = G1TrackingEnv(task, bank, 2, EnvConfig())
    try:
        assert full.push_scale() == 1.0
    finally:
        full.close()
    with pytest.raises(InvalidInput, match="push_ramp_steps"):
        EnvConfig(push_ramp_steps=-1)


def test_step_clamp_curriculum_is_off_then_tightens_to_the_gateways(bank: ReferenceBank) -> None:
    """Before the ramp a target jumps as far as the policy asks; inside it the bound shrinks from
    8× to 1× the gateway's; after it a target moves the gateway's step at most, as on the robot."""
    task = make_task("punch")
    env = G1TrackingEnv(task, bank, 2, EnvConfig(randomize=False, step_clamp_ramp_steps=(5, 15)))
    knee = JOINT_NAMES.index("left_knee_joint")
    col = list(env.action_idx).index(knee)
    gateway = env._max_target_step[knee]
    try:
        assert env.target_step_bound() is None
        a = torch.zeros(2, 29)
        a[:, col] = 2.0  # 0.7 rad from the default knee target: 3.5× the gateway's 0.2 rad step
        before = env._last_target[:, knee].copy()
        env.step(a)
        jump = env._last_target[:, knee] - before
        assert np.all(jump > 3.0 * gateway) and np.all(env.target_excess[:, knee] == 0.0)
        env.curriculum_step = 10  # half way: 8^(1/2) × the gateway's
        assert env.target_step_bound()[knee] == pytest.approx(np.sqrt(8.0) * gateway)
        env.curriculum_step = 15
        env.step(torch.zeros(2, 29))
        before = env._last_target[:, knee].copy()
        env.step(-a)
        assert np.allclose(np.abs(env._last_target[:, knee] - before), gateway)
        assert np.all(env.target_excess[:, knee] < -gateway)
    finally:
        env.close()
    for bad in ((10, 5), (-1, 5)):
        with pytest.raises(InvalidInput, match="step_clamp_ramp_steps"):
            EnvConfig(step_clamp_ramp_steps=bad)
    with pytest.raises(InvalidInput, match="step_clamp_ramp_steps"):
        EnvConfig(step_clamp_ramp_steps=(0, 5), target_speed_factor=None)


def test_the_punch_reach_kernel_is_felt_from_the_rest_pose(bank: ReferenceBank) -> None:
    """A wrist 0.65 m from the target (the default pose's distance) still earns reach reward in
    the window (σ 0.5 m: 0.18); at σ 0.2 m it was e⁻¹⁰ and a 26-minute run never moved the arm."""
    task = make_task("punch")
    env = G1TrackingEnv(task, bank, 2, EnvConfig(randomize=False))
    try:
        env.frame[:] = env.goal_frame  # inside the window
        wrist = env.view().key_pos[:, KEY_BODIES.index("right_wrist_yaw_link")].numpy()
        env.target_pos[:] = wrist + np.array([0.65, 0.0, 0.0])
        r = task.task_reward(env.view()).numpy()
        assert np.allclose(r, np.exp(-(0.65**2) / 0.5**2), atol=1e-6) and (r > 0.15).all()
        env.frame[:] = env.goal_frame + 100  # outside the window: nothing
        assert (task.task_reward(env.view()).numpy() == 0.0).all()
    finally:
        env.close()


@contextmanager
def _still_env(task_name: str, bank: ReferenceBank) -> Iterator[G1TrackingEnv]:
    """Two un-randomised envs of a task, closed afterwards."""
    env = G1TrackingEnv(make_task(task_name), bank, 2, EnvConfig(randomize=False))
    try:
        yield env
    finally:
        env.close()


def test_hand_tracking_rewards_closure_that_follows_the_reference(bank: ReferenceBank) -> None:
    """Pick tracks the reference's hand commands: the reward is 1 when the hands' closure is the
    reference's and 0 when both are the opposite (without it a grasp is found only by chance)."""
    from services.trainer.mdp import rewards as rw

    task = make_task("pick")
    assert "hand_state" in {t.name for t in task.reward_terms()}
    with _still_env("pick", bank) as env:
        v = env.view()
        f64 = torch.float64
        ref = torch.tensor([[0.0, 1.0], [1.0, 0.0]], dtype=f64)
        same = rw.hand_state(replace(v, hand_state=ref, ref_hand_state=ref))
        opposite = rw.hand_state(replace(v, hand_state=1 - ref, ref_hand_state=ref))
        assert torch.allclose(same, torch.ones(2, dtype=f64))
        assert torch.allclose(opposite, torch.zeros(2, dtype=f64))
        assert rw.hand_state(replace(v, hand_state=None)).eq(0).all()


def test_pick_shaping_follows_reach_and_lift_but_success_stays_the_appendixs(bank: ReferenceBank) -> None:
    from services.trainer.tasks.manipulation import PickTask

    task = make_task("pick")
    assert isinstance(task, PickTask)
    with _still_env("pick", bank) as env:
        v = env.view()
        wrist = v.key_pos[:, KEY_BODIES.index("right_wrist_yaw_link")]
        rest = v.object_rest_pos
        before = v.goal_frame - 10
        dx = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
        near = replace(v, frame=before, object_pos=wrist + 0.05 * dx)
        far = replace(v, frame=before, object_pos=wrist + 0.6 * dx)
        assert (task.task_reward(near) > task.task_reward(far) + 0.5).all()
        assert not task.success(near).any()
        after = v.goal_frame + 100  # after the window: no reach term, only the lift and r1
        low = replace(v, frame=after, object_pos=rest + torch.tensor([0.0, 0.0, 0.02], dtype=torch.float64))
        high = replace(v, frame=after, object_pos=rest + torch.tensor([0.0, 0.0, 0.2], dtype=torch.float64))
        assert torch.allclose(task.task_reward(low), torch.full((2,), 0.2, dtype=torch.float64))
        lifted = (high.object_pos[:, 2] > task.height_m).all()
        expect = torch.full((2,), 1.0 + float(lifted), dtype=torch.float64)
        assert torch.allclose(task.task_reward(high), expect)
        assert (task.success(high) == lifted).all() and not task.success(low).any()


def test_deep_squat_height_kernel_is_dense_in_the_window(bank: ReferenceBank) -> None:
    from services.trainer.tasks.manipulation import DeepSquatTask

    task = make_task("deep_squat")
    assert isinstance(task, DeepSquatTask)
    with _still_env("deep_squat", bank) as env:
        v = replace(env.view(), frame=env.view().goal_frame)
        target = v.target_pos.clone()
        at = replace(v, root_pos=target.clone())
        off = target.clone()
        off[:, 2] += 0.1
        above = replace(v, root_pos=off)
        assert torch.allclose(task.task_reward(at), torch.full((2,), 2.0, dtype=torch.float64))
        expect = float(np.exp(-(0.1**2) / task.height_sigma_m**2))
        assert torch.allclose(task.task_reward(above), torch.full((2,), expect, dtype=torch.float64))
        assert not task.success(above).any()
        outside = replace(above, frame=v.goal_frame + 100)
        assert (task.task_reward(outside) == 0).all()


def test_the_part_of_a_target_the_clamps_cut_is_a_cost(bank: ReferenceBank) -> None:
    """``target_clamp`` charges what the clamps took away: 0 for targets inside them, the excess
    (asked − sent, per joint, summed) for targets beyond; every skill task carries it."""
    from services.trainer.mdp import rewards as rw

    assert all(
        "target_clamp" in {t.name for t in make_task(n).reward_terms()}
        for n in ("punch", "deep_squat", "pick")
    )
    with _still_env("punch", bank) as env:
        hold = np.zeros((2, 29))  # ask for the target already sent: inside both clamps
        hold[:, : len(env.action_idx)] = (env._last_target - env.default_pos)[
            :, env.action_idx
        ] / env._action_scales
        env.step(torch.tensor(hold))
        assert np.abs(env.target_excess).max() < 1e-9
        assert float(rw.target_clamp(env.view()).abs().max()) < 1e-9
        sent_before = env._last_target.copy()
        env.step(torch.full((2, 29), 5.0))
        asked = np.tile(env.default_pos, (2, 1))
        asked[:, env.action_idx] += env._action_scales * np.clip(
            5.0, -env.env_cfg.action_clip, env.env_cfg.action_clip
        )
        np.testing.assert_allclose(env.target_excess, asked - env._last_target, atol=1e-12)
        assert (env._last_target != sent_before).any() and (env.target_excess[:, env.action_idx] > 0).any()
        cost = rw.target_clamp(env.view()).numpy()
        np.testing.assert_allclose(cost, np.abs(asked - env._last_target).sum(1), rtol=1e-9)
        assert (cost > 0).all()
        untracked = replace(env.view(), target_excess=None)
        assert float(rw.target_clamp(untracked).abs().max()) == 0.0


def test_targets_are_clamped_as_the_gateway_clamps_them(bank: ReferenceBank) -> None:
    """The env's joint targets obey the gateway's soft limit (0.9 of each range) and its step clamp
    (0.5 × velocity limit × period), so a trained policy is sent what it learnt with."""
    from services.robot_gateway import safety
    from services.robot_gateway.config import GatewaySettings

    settings = GatewaySettings()
    robot = g1()
    lo, hi = safety.soft_limits(robot.pos_lower, robot.pos_upper, settings.soft_limit_factor)
    max_step = settings.max_target_speed_factor * robot.vel_limit / 50.0
    env = G1TrackingEnv(make_task("punch"), bank, 2, EnvConfig(randomize=False, adaptive_sampling=False))
    try:
        start = env._last_target.copy()
        env.step(torch.full((2, 29), 90.0))  # far beyond every joint's range
        first = env._last_target.copy()
        driven = env.action_idx
        np.testing.assert_allclose(first[:, driven], np.minimum(start + max_step, hi)[:, driven], atol=1e-12)
        reached_hi = reached_lo = False
        for k in range(30):
            before = env._last_target.copy()
            _, _, done, _ = env.step(torch.full((2, 29), 90.0 if (k // 10) % 2 == 0 else -90.0))
            after = env._last_target
            assert (after <= hi + 1e-12).all() and (after >= lo - 1e-12).all()
            kept = ~done.numpy()
            assert (np.abs(after - before)[kept] <= max_step + 1e-12).all()
            reached_hi |= bool(np.isclose(after[kept][:, driven], hi[driven]).any())
            reached_lo |= bool(np.isclose(after[kept][:, driven], lo[driven]).any())
        assert reached_hi and reached_lo  # the soft limits, not the joint range, bound the targets
    finally:
        env.close()
    with pytest.raises(InvalidInput, match="target_limit_factor"):
        EnvConfig(target_limit_factor=1.5)
    with pytest.raises(InvalidInput, match="target_speed_factor"):
        EnvConfig(target_speed_factor=0.0)
