"""Vectorised MuJoCo G1 skill environment implementing rsl-rl's ``VecEnv``.

One policy step (50 Hz) = ``decimation`` physics steps of every environment in one call of
``mujoco.rollout`` (C++ thread pool, GIL released; one ``MjModel`` copy per env for domain
randomisation, one ``MjData`` per thread). The state between calls lives in one NumPy array of
MuJoCo full-physics states; actions, mocap poses and weld activations enter as rollout "control"
inputs. Python touches single environments only on reset, domain randomisation and hand
attachment events.

The paper's formulation (§II, §III-C; ``mode="autonomous"``, the default): the reference shapes
the reward and gives start states, never the input. ``policy`` observations are the task config's
layout (:data:`protos.policy.AUTONOMOUS_OBSERVATION`: IMU gyro and gravity, joint positions and
velocities, last action, hand closure, the task object's pose in the pelvis frame, the episode
clock), built by the functions the gateway uses (``protos.observations``), with noise; actions are
joint targets around the default pose. ``critic`` = the noiseless policy terms plus the task's
privileged terms (``TaskConfig.critic``: base velocity, reference errors, time to t_g).

``mode="tracking"`` is the earlier reference-conditioned variant (reference terms at t, t+0.1,
t+0.2 s in the observation, actions residual on the reference): a named option kept for
comparison, not the paper's; its policies need the reference replayed at run time.

An episode starts at a frame drawn over the whole clip (failure-adaptive bins, a failure charged
to the bin where it happened), runs through the clip's end and then ``TaskConfig.hold_s`` more with
the reference held at its last frame. The episode clock's phase is ``frame / (clip frames − 1)``,
resting at 1 during the hold. Rewards are the task's reward terms summed and multiplied by the
policy step (per-second weights, as mjlab), not clamped.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import mujoco
import numpy as np
import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from protos.embodiment import (
    DOF27_JOINT_INDICES,
    NUM_JOINTS,
    TARGET_SOFT_LIMIT_FACTOR,
    TARGET_SPEED_FACTOR,
    g1,
)
from protos.errors import InvalidInput
from protos.observations import ObsSources, build_observation
from protos.policy import CONTROL_HZ, DEFAULT_OBSERVATION, OBSERVATION_TERMS, ActionOffset, ObsTerm
from protos.reference_motion import ReferenceMotion, ReferenceWindow, offsets_in_frames
from protos.rotations import quat_mul_np, quat_to_mat_np
from services.common.g1_scene import PHYSICS_DT, scale_friction, set_box
from services.trainer.mdp.view import StepView
from services.trainer.physics import CONTROL_SPEC, STATE_SPEC, BackendName, PhysicsBackend, make_backend
from services.trainer.references import AdaptivePhaseSampler, ReferenceBank
from services.trainer.scene import build_scene_model
from services.trainer.tasks.base import TaskConfig

__all__ = [
    "CONTROL_SPEC",
    "STATE_SPEC",
    "STEP_CLAMP_RAMP_LOOSENESS",
    "EnvConfig",
    "G1TrackingEnv",
    "PolicyMode",
    "policy_observation_terms",
]


PolicyMode = Literal["autonomous", "tracking"]
"""``autonomous``: the paper's policy (no reference input, default-pose actions); ``tracking``: the
reference-conditioned, residual variant (not the paper's; needs the reference at run time)."""

STEP_CLAMP_RAMP_LOOSENESS = 8.0
"""At the start of the step-clamp curriculum (``EnvConfig.step_clamp_ramp_steps``) the bound is this
× the gateway's (knee: 1.6 rad per policy step, more than the exploration noise moves it)."""


def policy_observation_terms(
    task: TaskConfig | None = None, mode: PolicyMode = "autonomous"
) -> list[ObsTerm]:
    """The policy observation layout of ``mode``.

    Args:
        task: The task (its ``observations`` are the autonomous layout); None = the default task's.
        mode: ``autonomous`` (the task's layout) or ``tracking`` (proprioception + reference terms).
    """
    if mode == "autonomous":
        return list((task or TaskConfig()).observations)
    return [
        *DEFAULT_OBSERVATION,
        ObsTerm(name="ref_joint_pos", size=OBSERVATION_TERMS["ref_joint_pos"]),
        ObsTerm(name="ref_root", size=OBSERVATION_TERMS["ref_root"]),
        ObsTerm(name="ref_hand_state", size=OBSERVATION_TERMS["ref_hand_state"]),
    ]


@dataclass(frozen=True, kw_only=True)
class EnvConfig:
    """Simulation settings."""

    physics_dt: float = PHYSICS_DT
    """Physics (and PD) step, s: ``g1_scene.PHYSICS_DT`` (200 Hz), the sim robot's too."""
    control_hz: float = CONTROL_HZ
    """Policy rate, Hz (paper §III-C: 50)."""
    action_scale: float | None = None
    """rad per unit action for every joint; None = mjlab's G1 rule ``0.25 · τ_max / kp`` per joint
    (weak, stiff joints move less per unit: wrists ~0.07 rad, knees 0.35, ankles 0.44)."""
    mode: PolicyMode = "autonomous"
    """The paper's autonomous policy, or the reference-conditioned ``tracking`` variant."""
    action_clip: float = 100.0
    """Raw actions are clipped to ±this (rsl-rl's Gaussian is unbounded; a numerical guard only:
    the joint targets are clamped as the gateway clamps them, below). With the per-joint
    scales a wrist moves 0.075 rad per unit, so a reference wrist 1.6 rad from the default pose
    needs |a| ≈ 22."""
    target_limit_factor: float = TARGET_SOFT_LIMIT_FACTOR
    """Joint targets are clipped to this centred fraction of each joint's range — the gateway's
    soft limit, so that training sees the commands the robot gets. (At 1.0, the full range, a
    Punch policy held the right ankle-roll target beyond the 0.9 soft limit on 99 % of its steps;
    the gateway then clamped a joint on every tick.)"""
    target_speed_factor: float | None = TARGET_SPEED_FACTOR
    """A target moves at most this × the joint's velocity limit × the policy period per step
    (the gateway's step clamp, applied before the limit clip as there); None: unclamped."""
    hand_time_constant_s: float = 0.1
    """Lag of the hand closure behind its command (the sim robot's)."""
    attach_distance_m: float = 0.08
    """A closed hand this close to a graspable object's centre welds it."""
    soft_limit_factor: float = 0.95
    """Joint-limit cost starts at this fraction of the range."""
    threads: int = 1
    """Rollout threads of the ``mujoco`` backend (0/1: the calling thread)."""
    backend: BackendName = "mujoco"
    """Physics backend (``services.trainer.physics``): ``mujoco`` (MuJoCo C, CPU threads, the
    default), ``mjx`` (MuJoCo's JAX port) or ``warp`` (MuJoCo Warp), both float32 on ``device``."""
    device: str = "cpu"
    """Where the env's torch outputs (and PPO) live, and where ``mjx``/``warp`` run: ``cpu``, ``cuda``,
    ``cuda:i``."""
    randomize: bool = True
    """Domain randomisation on (off for deterministic tests and evaluation without DR)."""
    adaptive_sampling: bool = True
    """Failure-adaptive start phases over the whole clip (else every episode starts at frame 0 of
    a random clip: the evaluation)."""
    goal_focus: float = 0.0
    """With adaptive sampling, this fraction of episodes starts ``goal_lead_s`` before the clip's
    t_g instead (tasks with an interaction time only); 0 by default: adaptive starts over the whole
    clip already reach t_g, and the clock must be learnt from every phase."""
    goal_lead_s: tuple[float, float] = (0.7, 2.5)
    """Range of the lead before t_g of a goal-focused start, s (uniform)."""
    push_ramp_steps: int = 0
    """Push curriculum: over the first this many policy steps of every env (its ``curriculum_step``)
    the pushes' velocity grows linearly from 0 to the task's ``push_velocity`` — balance is learnt
    before it is tested. 0 = full pushes from the start (the evaluation's)."""
    step_clamp_ramp_steps: tuple[int, int] | None = None
    """Step-clamp curriculum ``(start, end)``, in policy steps of every env (its ``curriculum_step``):
    before ``start`` the step clamp is off (the soft limits stay), from ``start`` to ``end`` its
    bound shrinks geometrically from :data:`STEP_CLAMP_RAMP_LOOSENESS` × the gateway's to the
    gateway's, and from ``end`` on it is the gateway's — what the robot is sent. Standing is learnt
    without the clamp (it slows it: docs/benchmarks.md), the clamp is learnt before the run ends.
    None = the gateway's clamp from the first step (the evaluation's)."""

    def __post_init__(self) -> None:
        """Reject settings that cannot be sampled or run.

        Raises:
            InvalidInput: ``goal_focus`` outside [0, 1], ``goal_lead_s`` not 0 < lo ≤ hi, or a
                ``backend``/``device`` this installation cannot run (``physics.check_backend``).
        """
        if not 0.0 <= self.goal_focus <= 1.0:
            raise InvalidInput("goal_focus", f"must be in [0, 1], got {self.goal_focus}")
        lo, hi = self.goal_lead_s
        if not 0.0 < lo <= hi:
            raise InvalidInput("goal_lead_s", f"must be 0 < lo <= hi, got ({lo}, {hi})")
        if self.push_ramp_steps < 0:
            raise InvalidInput("push_ramp_steps", f"must be >= 0, got {self.push_ramp_steps}")
        if self.step_clamp_ramp_steps is not None:
            start, end = self.step_clamp_ramp_steps
            if self.target_speed_factor is None:
                raise InvalidInput(
                    "step_clamp_ramp_steps", "needs a step clamp (target_speed_factor is None)"
                )
            if not 0 <= start <= end:
                raise InvalidInput(
                    "step_clamp_ramp_steps", f"must be 0 <= start <= end, got ({start}, {end})"
                )
        if not 0.0 < self.target_limit_factor <= 1.0:
            raise InvalidInput("target_limit_factor", f"must be in (0, 1], got {self.target_limit_factor}")
        if self.target_speed_factor is not None and not self.target_speed_factor > 0.0:
            raise InvalidInput("target_speed_factor", f"must be > 0 or None, got {self.target_speed_factor}")
        from services.trainer.physics import check_backend

        check_backend(self.backend, self.device)

    def action_scales(self) -> np.ndarray:
        """(27,) rad per unit action of the action joints."""
        idx = list(DOF27_JOINT_INDICES)
        if self.action_scale is not None:
            return np.full(len(idx), float(self.action_scale))
        robot = g1()
        return 0.25 * robot.effort_limit[idx] / robot.kp[idx]

    @property
    def action_offset(self) -> ActionOffset:
        """What joint actions are offsets from: the default pose (autonomous) or the reference."""
        return "default_pose" if self.mode == "autonomous" else "reference"

    @property
    def decimation(self) -> int:
        """Physics steps per policy step."""
        return max(1, round(1.0 / (self.control_hz * self.physics_dt)))


class G1TrackingEnv(VecEnv):
    """N G1s tracking references of a :class:`ReferenceBank` in a task's scene."""

    def __init__(
        self,
        task: TaskConfig,
        bank: ReferenceBank,
        num_envs: int,
        cfg: EnvConfig | None = None,
        seed: int = 0,
    ) -> None:
        """Build the physics backend (model copies per env) and reset every env."""
        self.task, self.bank, self.num_envs = task, bank, int(num_envs)
        self.env_cfg = cfg or EnvConfig()
        self.cfg = {"task": task.name, "num_envs": num_envs}
        self.device = self.env_cfg.device
        self.rng = np.random.default_rng(seed)
        self.scene = build_scene_model(task.objects(), self.env_cfg.physics_dt)
        base = self.scene.model
        ec = self.env_cfg
        self.physics: PhysicsBackend = make_backend(ec.backend, base, self.num_envs, ec.device, ec.threads)
        """The physics of every env (``EnvConfig.backend``): owns the per-env model copies."""
        self._base_mass = base.body_mass.copy()
        self._base_ipos = base.body_ipos.copy()
        self._mass_bodies = [
            mujoco.mj_name2id(base, mujoco.mjtObj.mjOBJ_BODY, b) for b in ("pelvis", "torso_link")
        ]
        self._torso = self._mass_bodies[1]
        self._scratch = mujoco.MjData(base)
        self.nq, self.nv, self.nu = base.nq, base.nv, base.nu
        self.nstate = mujoco.mj_stateSize(base, STATE_SPEC)
        self.ncontrol = mujoco.mj_stateSize(base, CONTROL_SPEC)
        self._qpos0, self._qvel0 = 1, 1 + self.nq
        self._eq0 = self.nu
        self._mocap_pos0 = self.nu + base.neq
        self._mocap_quat0 = self._mocap_pos0 + 3 * base.nmocap
        robot = g1()
        self.robot = robot
        self.default_pos = robot.lock_waist(robot.default_pos)
        self.action_idx = np.array(DOF27_JOINT_INDICES)
        self._action_scales = self.env_cfg.action_scales()
        self.num_actions = len(DOF27_JOINT_INDICES) + 2
        mid, half = (robot.pos_upper + robot.pos_lower) / 2, (robot.pos_upper - robot.pos_lower) / 2
        f = self.env_cfg.soft_limit_factor
        self._limits = (torch.tensor(mid - f * half), torch.tensor(mid + f * half))
        self._target_bounds = robot.soft_bounds(self.env_cfg.target_limit_factor)
        speed = self.env_cfg.target_speed_factor
        self._max_target_step = None if speed is None else speed * robot.vel_limit / self.env_cfg.control_hz
        self._effort = torch.tensor(robot.effort_limit)
        self.obs_terms = policy_observation_terms(task, self.env_cfg.mode)
        self._noise_slices: list[tuple[slice, float]] = []
        start = 0
        for term in self.obs_terms:
            amplitude = task.domain.obs_noise.get(term.name, 0.0) * term.scale
            if amplitude > 0.0:
                self._noise_slices.append((slice(start, start + term.size), amplitude))
            start += term.size
        self._obs_dim = start
        self.hz = self.env_cfg.control_hz
        self.dt = 1.0 / self.hz
        self.offsets = offsets_in_frames(self.hz)
        self.hold_frames = round(task.hold_s * self.hz)
        self.max_episode_length = int(bank.clip_len.max()) + self.hold_frames
        self.sampler = AdaptivePhaseSampler(bank, seed=seed)
        self.reward_terms = task.reward_terms()
        self._eq_active0 = base.eq_active0.astype(np.float64)
        """Equalities active at reset (a locked joint's; hand welds start off)."""
        self._clip_goal = np.array(
            [
                task.episode(
                    bank.tasks[c],
                    bank.hand_pos[bank.clip_start[c] : bank.clip_start[c] + bank.clip_len[c]],
                    bank.key_pos[bank.clip_start[c] : bank.clip_start[c] + bank.clip_len[c]],
                    None,
                ).goal_frame
                for c in range(bank.num_clips)
            ]
            if task.name != "none"
            else np.zeros(bank.num_clips),
            dtype=np.int64,
        )
        """t_g of every clip, frames (0: the task has none)."""
        n = self.num_envs
        self.state = np.zeros((n, self.nstate))
        self.control = np.zeros((n, self.ncontrol))
        self.sensors = np.zeros((n, base.nsensordata))
        self.clip = np.zeros(n, dtype=np.int64)
        self.frame = np.zeros(n, dtype=np.int64)
        self.start_frame = np.zeros(n, dtype=np.int64)
        self.start_bin = np.zeros(n, dtype=np.int64)
        self.episode_length_buf = torch.zeros(n, dtype=torch.long)
        self.action = np.zeros((n, self.num_actions))
        self.prev_action = np.zeros((n, self.num_actions))
        self.hand_state = np.zeros((n, 2))
        self._last_target = np.tile(self.default_pos, (n, 1))
        self.target_excess = np.zeros((n, NUM_JOINTS))
        """Per env, the last step's joint targets minus those sent after the clamps, rad."""
        self.attached = np.full((n, 2), -1, dtype=np.int64)
        self.target_pos = np.zeros((n, 3))
        self.goal_frame = np.zeros(n, dtype=np.int64)
        self.object_rest = np.zeros((n, 3))
        self.push_timer = np.zeros(n)
        self.success = np.zeros(n, dtype=bool)
        self.success_strict = np.zeros(n, dtype=bool)
        self.min_error = np.full(n, np.inf)
        self.episodes_done = np.zeros(n, dtype=np.int64)
        """Finished episodes per env."""
        self.first_outcome = np.full((n, 4), np.nan)
        """Per env, its first episode's (success, control error m, terminated early, strict
        success) (evaluation)."""
        self.curriculum_step = 0
        """Policy steps every env has taken since training began (the push curriculum's clock;
        ``train`` sets it when it resumes a run)."""
        self.stats: dict[str, float] = self.empty_stats()
        """Running counts over finished episodes (the trainer reads and clears them per iteration)."""
        self._reset(np.arange(n))
        self._obs = self._observe()

    @staticmethod
    def empty_stats() -> dict[str, float]:
        """Zeroed running counts (:attr:`stats`)."""
        return {
            "episodes": 0,
            "eligible": 0,
            "successes": 0,
            "strict": 0,
            "error_sum": 0.0,
            "errors": 0,
            "terminated": 0,
            "length_s": 0.0,
        }

    # ------------------------------------------------------------------ VecEnv

    def get_observations(self) -> TensorDict:
        """The current observations (``policy``, ``critic``)."""
        return self._obs

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        """Apply ``actions`` (N, 29): 27 joint offsets then 2 hand commands; one 50 Hz step."""
        cfg = self.env_cfg
        a = np.clip(actions.detach().cpu().numpy().astype(np.float64), -cfg.action_clip, cfg.action_clip)
        self.prev_action, self.action = self.action, a
        target = np.tile(self.default_pos, (self.num_envs, 1))
        if cfg.mode == "tracking":
            target[:, self.action_idx] = self.bank.joint_pos[self._ref_index(1)][:, self.action_idx]
        target[:, self.action_idx] += self._action_scales * a[:, : len(self.action_idx)]
        desired = target.copy()
        bound = self.target_step_bound()
        if bound is not None:  # the gateway's order: step clamp, then the limits
            prev = self._last_target
            np.clip(target, prev - bound, prev + bound, out=target)
        np.clip(target, *self._target_bounds, out=target)
        self.target_excess = desired - target
        alpha = min(1.0, 1.0 / (self.hz * cfg.hand_time_constant_s))
        self.hand_state += alpha * ((a[:, len(self.action_idx) :] > 0.0) - self.hand_state)
        self._update_attachments()
        self.control[:, self.scene.actuator] = target
        state, sensors = self.physics.step(self.state, self.control, cfg.decimation)
        self.state[:] = state
        self.sensors[:] = sensors
        self._last_target = target
        self.frame += 1
        self.episode_length_buf += 1
        self.curriculum_step += 1
        view = self.view()
        terminated = self._terminated(view)
        view = replace(view, terminated=torch.from_numpy(terminated))
        reward, terms = self._reward(view)
        end = self.bank.clip_len[self.clip] - 1 + self.hold_frames
        time_out = (self.frame >= end) & ~terminated
        self.success |= self.task.success(view).numpy()
        self.success_strict |= self.task.success_strict(view).numpy()
        self.min_error = np.minimum(self.min_error, self.task.control_error(view).numpy())
        done = terminated | time_out
        extras: dict = {"time_outs": torch.from_numpy(time_out), "log": {}}
        for name, value in terms.items():
            extras["log"][f"/reward/{name}"] = value.mean()
        ids = np.flatnonzero(done)
        if ids.size:
            self._finish(ids, terminated[ids], extras["log"])
            self._reset(ids)
        self._push()
        self._obs = self._observe()
        if self.device != "cpu":
            extras["time_outs"] = extras["time_outs"].to(self.device)
            return self._obs, reward.float().to(self.device), torch.from_numpy(done).to(self.device), extras
        return self._obs, reward.float(), torch.from_numpy(done), extras

    # ------------------------------------------------------------------ state views

    def _ref_index(self, offset: np.ndarray | int = 0) -> np.ndarray:
        frame = np.clip(self.frame + offset, 0, self.bank.clip_len[self.clip] - 1)
        return self.bank.clip_start[self.clip] + frame

    def _object_world(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3), (N, 4) pose of the first scene object (zeros / identity without one)."""
        n = self.num_envs
        objects = self.scene.objects
        if not objects:
            return np.zeros((n, 3)), np.tile([1.0, 0, 0, 0], (n, 1))
        name = objects[0].name
        if name in self.scene.mocap_of:
            k = self.scene.mocap_of[name]
            pos = self.control[:, self._mocap_pos0 + 3 * k : self._mocap_pos0 + 3 * k + 3]
            quat = self.control[:, self._mocap_quat0 + 4 * k : self._mocap_quat0 + 4 * k + 4]
            return pos.copy(), quat.copy()
        adr = self._qpos0 + self.scene.free_qpos_of.get(name, 0)
        if name in self.scene.free_qpos_of:
            return self.state[:, adr : adr + 3].copy(), self.state[:, adr + 3 : adr + 7].copy()
        return np.tile(objects[0].pos, (n, 1)), np.tile(objects[0].quat, (n, 1))

    def view(self) -> StepView:
        """The current :class:`StepView` (torch, float64)."""
        s, sc = self.state, self.scene
        qpos, qvel = s[:, self._qpos0 : self._qpos0 + self.nq], s[:, self._qvel0 : self._qvel0 + self.nv]
        q, dq = qpos[:, sc.qpos_adr], qvel[:, sc.qvel_adr]
        target = self._last_target
        tau = np.clip(
            self.robot.kp * (target - q) - self.robot.kd * dq,
            -self.robot.effort_limit,
            self.robot.effort_limit,
        )
        idx = self._ref_index()
        b = self.bank
        obj_pos, _ = self._object_world()
        slide = np.zeros(self.num_envs)
        if sc.slide_qpos_of:
            slide = s[:, self._qpos0 + next(iter(sc.slide_qpos_of.values()))]
        t = torch.from_numpy
        return StepView(
            frame=t(self.frame.copy()),
            root_pos=t(qpos[:, :3].copy()),
            root_quat=t(qpos[:, 3:7] / np.linalg.norm(qpos[:, 3:7], axis=1, keepdims=True)),
            root_lin_vel_w=t(qvel[:, :3].copy()),
            root_ang_vel_b=t(qvel[:, 3:6].copy()),
            q=t(q.copy()),
            dq=t(dq.copy()),
            torque=t(tau),
            key_pos=t(self.sensors[:, sc.key_pos].copy()),
            foot_vel=t(self.sensors[:, sc.foot_vel].copy()),
            foot_z=t(self.sensors[:, sc.key_pos[4:6, 2]].copy()),
            action=t(self.action.copy()),
            prev_action=t(self.prev_action.copy()),
            ref_root_pos=t(b.root_pos[idx]),
            ref_root_quat=t(b.root_quat[idx]),
            ref_root_lin_vel_w=t(b.root_lin_vel_w[idx]),
            ref_root_ang_vel_b=t(b.root_ang_vel_b[idx]),
            ref_q=t(b.joint_pos[idx]),
            ref_key_pos=t(b.key_pos[idx]),
            pos_lower=self._limits[0],
            pos_upper=self._limits[1],
            effort_limit=self._effort,
            object_pos=t(obj_pos),
            object_rest_pos=t(self.object_rest.copy()),
            slide_pos=t(np.asarray(slide, dtype=np.float64).copy()),
            target_pos=t(self.target_pos.copy()),
            goal_frame=t(self.goal_frame.copy()),
            phase=t(self.phase()),
            terminated=torch.zeros(self.num_envs, dtype=torch.bool),
            hand_state=t(self.hand_state.copy()),
            ref_hand_state=t(np.asarray(b.hand_state[idx], dtype=np.float64)),
            target_excess=t(self.target_excess.copy()),
        )

    def phase(self) -> np.ndarray:
        """(N,) the episode clock's phase: frame / (clip frames − 1), resting at 1 in the hold."""
        return np.clip(self.frame / np.maximum(1, self.bank.clip_len[self.clip] - 1), 0.0, 1.0)

    def clip_duration_s(self) -> np.ndarray:
        """(C,) T of every clip's clock, s."""
        return (self.bank.clip_len - 1) / self.hz

    def clip_goal_frame(self) -> np.ndarray:
        """(C,) t_g of every clip, frames (0: the task has none)."""
        return self._clip_goal.copy()

    def qpos(self, i: int) -> np.ndarray:
        """(nq,) env ``i``'s current generalised positions (for rendering)."""
        return self.state[i, self._qpos0 : self._qpos0 + self.nq].copy()

    def mocap(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Env ``i``'s mocap body poses: (nmocap, 3) positions, (nmocap, 4) quaternions."""
        m = self.scene.model.nmocap
        pos = self.control[i, self._mocap_pos0 : self._mocap_pos0 + 3 * m].reshape(m, 3)
        quat = self.control[i, self._mocap_quat0 : self._mocap_quat0 + 4 * m].reshape(m, 4)
        return pos.copy(), quat.copy()

    def export_reference(self) -> ReferenceMotion:
        """The reference the gateway should play: clip 0, from where its episodes start.

        With every episode goal-focused (``goal_focus`` 1) the policy never learnt the lead-in
        before ``t_g − goal_lead_s[1]``, so the clip is cropped to start there.
        """
        motion = self.bank.motions[0]
        goal = int(self._clip_goal[0])
        if self.env_cfg.goal_focus < 1.0 or goal <= 0:
            return motion
        start = max(0, goal - round(self.env_cfg.goal_lead_s[1] * self.hz))
        return motion.crop(start)

    # ------------------------------------------------------------------ MDP

    def _reward(self, v: StepView) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Σ weight · term over the task's reward terms, times the policy step (no clamp)."""
        weighted = {t.name: (t.weight * self.dt) * t(v) for t in self.reward_terms if t.weight != 0.0}
        total = torch.stack(list(weighted.values())).sum(0) if weighted else torch.zeros(self.num_envs)
        return total, weighted

    def _terminated(self, v: StepView) -> np.ndarray:
        out = np.zeros(self.num_envs, dtype=bool)
        self.termination_hits: dict[str, np.ndarray] = {}
        """Per termination term, which envs it ended at the last step."""
        for term in self.task.terminations:
            hit = term(v).numpy()
            self.termination_hits[term.name] = hit
            out |= hit
        self.termination_hits["non_finite"] = np.asarray(~np.isfinite(self.state).all(axis=1), dtype=bool)
        return out | self.termination_hits["non_finite"]

    def _finish(self, ids: np.ndarray, failed: np.ndarray, log: dict) -> None:
        if self.env_cfg.adaptive_sampling:
            # a failure is charged to the bin where it happened, not where the episode started
            where = np.minimum(self.frame[ids], self.bank.clip_len[self.clip[ids]] - 1)
            self.sampler.update(self.sampler.bin_of(self.clip[ids], where), failed)
        # only episodes that started before the window opened say whether the task was achieved
        eligible = self.start_frame[ids] < self.goal_frame[ids] - round(self.task.window_s * self.hz)
        first = ids[self.episodes_done[ids] == 0]
        if first.size:
            self.first_outcome[first, 0] = self.success[first]
            self.first_outcome[first, 1] = self.min_error[first]
            self.first_outcome[first, 2] = failed[self.episodes_done[ids] == 0]
            self.first_outcome[first, 3] = self.success_strict[first]
        self.episodes_done[ids] += 1
        st = self.stats
        st["episodes"] += int(ids.size)
        st["eligible"] += int(eligible.sum())
        st["successes"] += int((self.success[ids] & eligible).sum())
        st["strict"] += int((self.success_strict[ids] & eligible).sum())
        st["terminated"] += int(failed.sum())
        st["length_s"] += float(self.episode_length_buf[torch.from_numpy(ids)].sum()) / self.hz
        errors = self.min_error[ids][eligible & np.isfinite(self.min_error[ids])]
        st["error_sum"] += float(errors.sum())
        st["errors"] += int(errors.size)
        log["/episode/terminated"] = torch.tensor(float(failed.mean()))
        for name, hit in self.termination_hits.items():  # share of the finished episodes each ended
            log[f"/termination/{name}"] = torch.tensor(float(hit[ids].mean()))
        if eligible.any():
            log["/task/success"] = torch.tensor(float(self.success[ids][eligible].mean()))

    # ------------------------------------------------------------------ resets and randomisation

    def _reset(self, ids: np.ndarray) -> None:
        cfg, dr, b = self.env_cfg, self.task.domain, self.bank
        k = ids.size
        if cfg.adaptive_sampling:
            bins, clips, frames = self.sampler.sample(k)
            focus = (self.rng.random(k) < cfg.goal_focus) & (self._clip_goal[clips] > 0)
            if focus.any():
                lo, hi = (round(x * self.hz) for x in cfg.goal_lead_s)
                lead = self.rng.integers(lo, hi + 1, int(focus.sum()))
                frames[focus] = np.maximum(0, self._clip_goal[clips[focus]] - lead)
                bins[focus] = self.sampler.bin_of(clips[focus], frames[focus])
        else:
            bins, clips, frames = (
                np.zeros(k, dtype=np.int64),
                self.rng.integers(0, b.num_clips, k),
                np.zeros(k, dtype=np.int64),
            )
        self.start_bin[ids], self.clip[ids], self.frame[ids], self.start_frame[ids] = (
            bins,
            clips,
            frames,
            frames,
        )
        idx = b.clip_start[clips] + frames
        noise = cfg.randomize
        qpos = np.zeros((k, self.nq))
        qvel = np.zeros((k, self.nv))
        qpos[:, :3] = b.root_pos[idx]
        qpos[:, 3:7] = b.root_quat[idx]
        jp = b.joint_pos[idx] + (
            self.rng.uniform(-1, 1, (k, NUM_JOINTS)) * dr.init_joint_pos if noise else 0.0
        )
        # the waist roll/pitch are locked (equalities at 0, as on the robot): start there too
        jp = self.robot.lock_waist(np.clip(jp, self.robot.pos_lower, self.robot.pos_upper))
        qpos[:, self.scene.qpos_adr] = jp
        self._last_target[ids] = np.clip(jp, *self._target_bounds)  # the step clamp's start
        self.target_excess[ids] = 0.0
        if noise:
            qpos[:, :2] += self.rng.uniform(-1, 1, (k, 2)) * dr.init_root_pos_m
        qvel[:, :3] = b.root_lin_vel_w[idx]
        qvel[:, 3:6] = b.root_ang_vel_b[idx]
        qvel[:, self.scene.qvel_adr] = self.robot.lock_waist(b.joint_vel[idx])
        self.control[ids, self._eq0 : self._eq0 + self.scene.model.neq] = self._eq_active0
        self.attached[ids] = -1
        for j, i in enumerate(ids):
            c = int(clips[j])
            s, n = int(b.clip_start[c]), int(b.clip_len[c])
            rng = self.rng if noise else None
            ep = self.task.episode(b.tasks[c], b.hand_pos[s : s + n], b.key_pos[s : s + n], rng)
            self.target_pos[i], self.goal_frame[i] = ep.target_pos, ep.goal_frame
            self.object_rest[i] = ep.target_pos
            for o_idx, obj in enumerate(self.scene.objects):
                nominal = np.r_[obj.pos, obj.quat]
                pose = np.asarray(ep.object_poses.get(obj.name, nominal))
                if o_idx == 0:
                    self.object_rest[i] = pose[:3]
                if obj.name in self.scene.mocap_of:
                    m = self.scene.mocap_of[obj.name]
                    self.control[i, self._mocap_pos0 + 3 * m : self._mocap_pos0 + 3 * m + 3] = pose[:3]
                    self.control[i, self._mocap_quat0 + 4 * m : self._mocap_quat0 + 4 * m + 4] = pose[3:]
                elif obj.name in self.scene.free_qpos_of:
                    a = self.scene.free_qpos_of[obj.name]
                    qpos[j, a : a + 7] = pose
            self._set_sizes(int(i), ep.object_sizes)
            if noise:
                self._randomize_model(int(i))
        state = np.zeros((k, self.nstate))
        state[:, self._qpos0 : self._qpos0 + self.nq] = qpos
        state[:, self._qvel0 : self._qvel0 + self.nv] = qvel
        self.state[ids] = state
        self.physics.sync_models(ids)
        self.sensors[ids] = 0.0
        self.sensors[np.ix_(ids, self.scene.key_pos.reshape(-1))] = b.key_pos[idx].reshape(k, -1)
        self.hand_state[ids] = b.hand_state[idx]
        self.action[ids] = 0.0
        self.prev_action[ids] = 0.0
        self.episode_length_buf[torch.from_numpy(ids)] = 0
        self.success[ids] = False
        self.success_strict[ids] = False
        self.min_error[ids] = np.inf
        push_lo, push_hi = self.task.domain.push_interval_s
        self.push_timer[ids] = self.rng.uniform(push_lo, push_hi, k)

    def _set_sizes(self, i: int, sizes: dict[str, np.ndarray]) -> None:
        """Give env ``i``'s object boxes this episode's extents (nominal for the others).

        Mass and inertia follow the size (``g1_scene.set_box``: a movable object keeps its
        configured mass, the others density × volume), then ``mj_setConst`` refreshes what
        derives from them (before any weld of the episode sets its pose).
        """
        m, base = self.models[i], self.scene.model
        changed = False
        for name, body in self.scene.object_body_of.items():
            g = int(base.body_geomadr[body])
            half = sizes[name] / 2.0 if name in sizes else base.geom_size[g]
            if np.array_equal(m.geom_size[g], half):
                continue
            set_box(m, g, half, self.scene.object_mass_of[name])
            changed = True
        if changed:
            mujoco.mj_setConst(m, self._scratch)

    def _randomize_model(self, i: int) -> None:
        dr, m = self.task.domain, self.models[i]
        scale_friction(m, self.scene.model, self.rng.uniform(*dr.friction))  # geoms and contact pairs
        m.body_mass[self._mass_bodies] = self._base_mass[self._mass_bodies] * self.rng.uniform(
            *dr.mass_scale, 2
        )
        m.body_ipos[self._torso] = self._base_ipos[self._torso] + self.rng.uniform(-1, 1, 3) * dr.com_offset_m

    def target_step_bound(self) -> np.ndarray | None:
        """Per joint, how far a target may move in this step, rad (None: no step clamp now).

        The gateway's bound, or under ``step_clamp_ramp_steps`` none before its start and a
        geometrically shrinking multiple of it up to its end.
        """
        bound, ramp = self._max_target_step, self.env_cfg.step_clamp_ramp_steps
        if bound is None or ramp is None:
            return bound
        start, end = ramp
        if self.curriculum_step < start:
            return None
        if self.curriculum_step >= end:
            return bound
        u = (self.curriculum_step - start) / (end - start)
        return bound * STEP_CLAMP_RAMP_LOOSENESS ** (1.0 - u)

    def push_scale(self) -> float:
        """Share of the task's push velocity the pushes have now (the curriculum, 1 without one)."""
        ramp = self.env_cfg.push_ramp_steps
        return 1.0 if ramp <= 0 else min(1.0, self.curriculum_step / ramp)

    def _push(self) -> None:
        if not self.env_cfg.randomize:
            return
        self.push_timer -= 1.0 / self.hz
        due = np.flatnonzero(self.push_timer <= 0.0)
        if due.size:
            v = self.task.domain.push_velocity * self.push_scale()
            self.state[due, self._qvel0 : self._qvel0 + 2] += self.rng.uniform(-v, v, (due.size, 2))
            lo, hi = self.task.domain.push_interval_s
            self.push_timer[due] = self.rng.uniform(lo, hi, due.size)

    def _update_attachments(self) -> None:
        """Weld a graspable object to a closed hand near it; release it when the hand opens."""
        sc = self.scene
        if not sc.weld_of:
            return
        closed = self.hand_state > 0.5
        hands = self.sensors[:, sc.hand_pos]  # (N, 2, 3)
        for h in range(2):
            release = np.flatnonzero((self.attached[:, h] >= 0) & ~closed[:, h])
            for i in release:
                self.control[i, self._eq0 + self.attached[i, h]] = 0.0
                self.attached[i, h] = -1
            for name in sc.free_qpos_of:
                eq = sc.weld_of[(h, name)]
                a = self._qpos0 + sc.free_qpos_of[name]
                near = (
                    np.linalg.norm(hands[:, h] - self.state[:, a : a + 3], axis=1)
                    < self.env_cfg.attach_distance_m
                )
                for i in np.flatnonzero(near & closed[:, h] & (self.attached[:, h] < 0)):
                    self._attach(int(i), h, eq)

    def _attach(self, i: int, hand: int, eq: int) -> None:
        """Set weld ``eq`` of env ``i`` to the current hand-object relative pose and activate it."""
        m, d = self.models[i], self._scratch
        mujoco.mj_setState(m, d, self.state[i], STATE_SPEC)
        mujoco.mj_kinematics(m, d)
        b1, b2 = int(m.eq_obj1id[eq]), int(m.eq_obj2id[eq])
        R1 = d.xmat[b1].reshape(3, 3)
        m.eq_data[eq, 0:3] = 0.0  # anchor at body2's origin, in body2's frame
        m.eq_data[eq, 3:6] = R1.T @ (d.xpos[b2] - d.xpos[b1])
        q1_inv = d.xquat[b1] * np.array([1.0, -1, -1, -1])
        m.eq_data[eq, 6:10] = quat_mul_np(q1_inv, d.xquat[b2])
        m.eq_data[eq, 10] = 1.0
        self.control[i, self._eq0 + eq] = 1.0
        self.attached[i, hand] = eq
        self.physics.sync_models(np.array([i]))

    # ------------------------------------------------------------------ observations

    def _window(self) -> ReferenceWindow:
        b = self.bank
        last = b.clip_len[self.clip][:, None] - 1
        idx = b.clip_start[self.clip][:, None] + np.clip(self.frame[:, None] + self.offsets[None, :], 0, last)
        return ReferenceWindow(b.joint_pos[idx], b.root_features[idx], b.hand_state[idx])

    def sources(self) -> ObsSources:
        """The shared observation inputs of every env (noiseless sensor values)."""
        s, sc = self.state, self.scene
        qpos, qvel = s[:, self._qpos0 : self._qpos0 + self.nq], s[:, self._qvel0 : self._qvel0 + self.nv]
        quat, gyro = qpos[:, 3:7].copy(), qvel[:, 3:6].copy()  # imu_in_pelvis is aligned with the pelvis
        q, dq = qpos[:, sc.qpos_adr].copy(), qvel[:, sc.qvel_adr].copy()
        obj_pos, obj_quat = self._object_world()
        R_wp = quat_to_mat_np(qpos[:, 3:7])
        pos_b = np.einsum("nji,nj->ni", R_wp, obj_pos - qpos[:, :3])
        quat_b = quat_mul_np(qpos[:, 3:7] * np.array([1.0, -1, -1, -1]), obj_quat)
        return ObsSources(
            imu_quat=quat,
            gyro=gyro,
            q=q,
            dq=dq,
            hand_state=self.hand_state.copy(),
            object_pose=np.concatenate([pos_b, quat_b], axis=1),
            last_action=self.action.copy(),
            default_joint_pos=self.default_pos,
            reference=self._window() if self.env_cfg.mode == "tracking" else None,
            phase=self.phase(),
        )

    def _noise(self) -> np.ndarray:
        """(N, obs_dim) uniform sensor noise on the noisy terms, scaled like their term."""
        out = np.zeros((self.num_envs, self._obs_dim), dtype=np.float32)
        for sl, amplitude in self._noise_slices:
            out[:, sl] = self.rng.uniform(-amplitude, amplitude, (self.num_envs, sl.stop - sl.start))
        return out

    def _observe(self) -> TensorDict:
        clean = build_observation(self.obs_terms, self.sources())
        policy = clean + self._noise() if self.env_cfg.randomize else clean
        v = self.view()
        privileged = [term(v).numpy() for term in self.task.critic]
        critic = np.concatenate([clean, *privileged], axis=1)
        return TensorDict(
            {"policy": torch.from_numpy(policy), "critic": torch.from_numpy(critic.astype(np.float32))},
            batch_size=[self.num_envs],
            device=None if self.device == "cpu" else self.device,
        )

    @property
    def models(self) -> list[mujoco.MjModel]:
        """One ``MjModel`` copy per env (domain randomisation edits them; the backend's)."""
        return self.physics.models

    def close(self) -> None:
        """Release the physics backend (threads, device memory)."""
        self.physics.close()
