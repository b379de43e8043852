"""A MuJoCo G1 that speaks the robot protocol: ``dreamctl sim-robot --task T``.

The shared G1 scene of ``services.common.g1_scene`` (the trainer's too: by default the same
200 Hz physics, and waist roll and pitch locked by equality constraints, as on the real robot)
with its position actuators turned into torque motors (limits = the MJCF effort limits), so the
PD law of the command runs here at the physics rate exactly as on the real robot's motor
drivers::

    tau = clip(tau_ff + kp (q* − q) + kd (dq* − dq), −effort, effort)

The locked waist joints' motors have zero gain: their commands move nothing (``tau_est`` 0).

Damping (the robot's own, and a damping command: ``kp`` 0) is integrated implicitly, as joint
damping (``dof_damping = kd``) under the ``implicitfast`` integrator, not as an explicit torque:
``kd·dt / I`` is about 10 for a wrist (armature 0.0036 kg·m², kd 8, dt 5 ms), and an explicit
``−kd·dq`` at 200 Hz made the "safe" mode shake the wrists and ankles at up to 30 rad/s
(measured on the harnessed robot). The damping torque is reported in ``tau_est``.

Without a fresh command (none yet, older than ``cmd_timeout_s``, or after an e-stop until an
operator's reset arrives on the ``reset`` key: :meth:`SimRobot.clear_estop`; no command clears
it) it holds the damping mode ``tau = −damping_kd·dq``.
The IMU is the pelvis IMU site (``imu_in_pelvis``: orientation, gyro, accelerometer sensors).
The G1's rubber hands have no actuators; the hand state follows the hand command with a
first-order lag. Task scenes come from :data:`SCENES`, a registry the trainer's tasks extend.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from protos.embodiment import JOINT_NAMES, g1
from protos.errors import InvalidInput
from protos.robot import (
    CMD_FLAG_DAMPING,
    STATE_FLAG_DAMPING,
    STATE_FLAG_OBJECT_VALID,
    CommandMsg,
    StateMsg,
)
from services.common.g1_scene import PHYSICS_HZ, load_g1_scene_spec, locked_actuators
from services.common.render import render_gif

__all__ = ["SCENES", "SceneSpec", "SimRobot", "VideoRecorder", "build_model", "register_scene"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class SceneSpec:
    """A task scene: how to add its objects to the G1 spec, and which body is the task object.

    Attributes:
        name: Task name (``--task``), shared with the trainer's task names.
        build: Adds the task's bodies to the ``MjSpec`` (floor and robot are there already).
        object_body: Body whose pose is the task observation, or None.
    """

    name: str
    build: Callable[[mujoco.MjSpec], None]
    object_body: str | None = None


HARNESS_HEIGHT = 0.85
"""Pelvis height in harness mode, m: the standing height 0.755 m plus clearance for the feet."""

SCENES: dict[str, SceneSpec] = {}
"""Task scenes by name; add one with :func:`register_scene`."""


def register_scene(scene: SceneSpec) -> SceneSpec:
    """Add (or replace) a scene in :data:`SCENES`; returns it."""
    SCENES[scene.name] = scene
    return scene


def _no_objects(spec: mujoco.MjSpec) -> None:
    """Flat floor only."""


def _punch_target(spec: mujoco.MjSpec) -> None:
    """A non-colliding target sphere, 0.45 m ahead of the pelvis at chest height.

    A mocap body: a task command moves it (:meth:`SimRobot.place_target`) without recompiling.
    """
    body = spec.worldbody.add_body(name="target", pos=[0.45, 0.0, 1.0], mocap=True)
    body.add_geom(
        type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.05, 0, 0], contype=0, conaffinity=0, rgba=[1, 0.2, 0.2, 1]
    )
    body.add_site(name="target_site", size=[0.01, 0.01, 0.01])


register_scene(SceneSpec("none", _no_objects))
register_scene(SceneSpec("punch", _punch_target, object_body="target"))


def build_model(task: str, physics_hz: float = PHYSICS_HZ, harness: bool = False) -> mujoco.MjModel:
    """Compile the G1 in ``task``'s scene with torque motors and timestep ``1 / physics_hz``.

    ``harness`` fixes the pelvis in the world at :data:`HARNESS_HEIGHT` (feet off the floor), like
    the gantry a real G1 hangs in during bring-up: joints move, the base does not (no free joint,
    no keyframes; :meth:`SimRobot.reset` then sets the default pose directly).

    Raises:
        InvalidInput: Unknown task, or a rate outside 100–2000 Hz.
    """
    if task not in SCENES:
        raise InvalidInput("task", f"unknown task {task!r} (known: {', '.join(sorted(SCENES))})")
    if not 100.0 <= physics_hz <= 2000.0:
        raise InvalidInput("physics_hz", f"must be in [100, 2000], got {physics_hz}")
    spec = load_g1_scene_spec(1.0 / physics_hz)
    SCENES[task].build(spec)
    if harness:
        pelvis = spec.body("pelvis")
        spec.delete(pelvis.first_joint())
        for key in list(spec.keys):
            spec.delete(key)
        pelvis.pos = [0.0, 0.0, HARNESS_HEIGHT]
    model = spec.compile()
    effort = g1().effort_limit
    for i, name in enumerate(JOINT_NAMES):
        act = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
        model.actuator_gaintype[act] = mujoco.mjtGain.mjGAIN_FIXED
        model.actuator_gainprm[act, :] = 0.0
        model.actuator_gainprm[act, 0] = 1.0
        model.actuator_biastype[act] = mujoco.mjtBias.mjBIAS_NONE
        model.actuator_biasprm[act, :] = 0.0
        model.actuator_ctrlrange[act] = (-effort[i], effort[i])
        model.actuator_ctrllimited[act] = 1
    model.actuator_gainprm[locked_actuators(model), 0] = 0.0
    return model


def _sensor(model: mujoco.MjModel, name: str) -> slice:
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, name)
    if sid < 0:
        raise ValueError(f"G1 model has no sensor {name!r}")
    adr = int(model.sensor_adr[sid])
    return slice(adr, adr + int(model.sensor_dim[sid]))


class SimRobot:
    """The simulated robot: PD/damping at the physics rate, state read-out in protocol form."""

    def __init__(
        self,
        task: str = "none",
        physics_hz: float = PHYSICS_HZ,
        damping_kd: float = 8.0,
        cmd_timeout_s: float = 0.1,
        hand_time_constant_s: float = 0.1,
        harness: bool = False,
        hold_s: float | None = None,
    ) -> None:
        """Build the model and reset to the ``knees_bent`` keyframe.

        Args:
            task: Scene name in :data:`SCENES`.
            physics_hz: Physics (and PD) rate, Hz; the trainer's by default (``PHYSICS_HZ``).
            damping_kd: kd of the robot's own damping mode (unitree_rl_gym: 8).
            cmd_timeout_s: A command older than this no longer drives the motors.
            hand_time_constant_s: Lag of the (unactuated) hands behind their command.
            harness: Hang the pelvis from the world (see :func:`build_model`).
            hold_s: A bring-up gantry that lets go: the pelvis is held at its start pose (the
                joints move freely under their commands) until this many seconds after the
                first command, then released onto the floor. With the gateway's 2 s ramp-in,
                ``hold_s`` 2 releases the robot as the policy starts. None: free from the start.
        """
        if hold_s is not None and (harness or hold_s < 0):
            raise InvalidInput("hold_s", "needs a free-standing robot (no harness) and a value >= 0")
        self.hold_ns = None if hold_s is None else round(hold_s * 1e9)
        self.task = task
        self.model = build_model(task, physics_hz, harness)
        self.data = mujoco.MjData(self.model)
        self.dt = float(self.model.opt.timestep)
        self.damping_kd = damping_kd
        self.cmd_timeout_ns = round(cmd_timeout_s * 1e9)
        self.hand_alpha = min(1.0, self.dt / hand_time_constant_s)
        m = self.model
        jids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in JOINT_NAMES]
        self._qadr = np.array([m.jnt_qposadr[j] for j in jids])
        self._vadr = np.array([m.jnt_dofadr[j] for j in jids])
        self._act = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in JOINT_NAMES])
        self._effort = g1().effort_limit
        self._damping_kd = np.zeros(len(JOINT_NAMES))  # the implicit joint damping in use
        self._quat, self._gyro = _sensor(m, "orientation_pelvis"), _sensor(m, "gyro_pelvis")
        self._accel = _sensor(m, "accelerometer_pelvis")
        self._pelvis = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "pelvis")
        obj = SCENES[task].object_body
        self._object = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, obj) if obj else -1
        self._mocap = int(m.body_mocapid[self._object]) if self._object >= 0 else -1
        self._target_pos: np.ndarray | None = None  # placed by the next step (the physics thread)
        self._cmd: tuple[CommandMsg, int] | None = None
        self.estopped = False
        """Latched by an e-stop; cleared only by :meth:`clear_estop` (a reset message), never a command."""
        self.hand_state = np.zeros(2)
        self.damping = True
        """Whether the last step ran the damping mode."""
        self.reset()

    def reset(self) -> None:
        """Standing ``knees_bent`` keyframe with the waist at its lock (0), no command."""
        key = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_KEY, "knees_bent")
        if key >= 0:
            mujoco.mj_resetDataKeyframe(self.model, self.data, key)
        else:  # harness: no free joint, no keyframes
            mujoco.mj_resetData(self.model, self.data)
            self.data.qpos[self._qadr] = g1().default_pos
        self.data.qpos[self._qadr] = g1().lock_waist(self.data.qpos[self._qadr])
        mujoco.mj_forward(self.model, self.data)
        self._cmd, self.estopped, self.hand_state = None, False, np.zeros(2)
        self._hold_pose = self.data.qpos[:7].copy()
        self._first_cmd_ns: int | None = None

    def apply(self, cmd: CommandMsg, rx_ns: int) -> None:
        """Take ``cmd`` (received at monotonic ``rx_ns``) as the latest command (ignored while e-stopped)."""
        self._cmd = (cmd, rx_ns)
        if self._first_cmd_ns is None:
            self._first_cmd_ns = rx_ns

    def place_target(self, pos: np.ndarray) -> None:
        """Move the task object to ``pos`` (3,) m, world = start frame, from the next :meth:`step`.

        The sim robot starts at the world origin facing +x, so a task command's start-frame
        target is its world position. Safe to call from another thread (the step applies it).

        Raises:
            InvalidInput: The scene has no movable (mocap) task object.
        """
        if self._mocap < 0:
            raise InvalidInput("target_pos", f"task {self.task!r} has no movable task object to place")
        self._target_pos = np.asarray(pos, dtype=np.float64).reshape(3).copy()

    @property
    def object_pos(self) -> np.ndarray | None:
        """(3,) world position of the task object (its mocap position), or None without one."""
        return None if self._mocap < 0 else self.data.mocap_pos[self._mocap].copy()

    def held(self, now_ns: int | None = None) -> bool:
        """Whether the gantry of ``hold_s`` still holds the pelvis at monotonic ``now_ns``."""
        if self.hold_ns is None:
            return False
        now = time.monotonic_ns() if now_ns is None else now_ns
        return self._first_cmd_ns is None or now - self._first_cmd_ns < self.hold_ns

    def estop(self) -> None:
        """Enter damping until :meth:`clear_estop`."""
        self.estopped = True

    def clear_estop(self) -> None:
        """Leave the e-stop latch (an operator's reset): the next fresh command drives again."""
        self.estopped = False

    @property
    def q(self) -> np.ndarray:
        """(29,) joint positions."""
        return self.data.qpos[self._qadr].copy()

    def step(self, now_ns: int | None = None) -> None:
        """One physics step with the torques of the latest command (or damping)."""
        now = time.monotonic_ns() if now_ns is None else now_ns
        d, cmd = self.data, self._cmd
        if self._target_pos is not None:
            d.mocap_pos[self._mocap], self._target_pos = self._target_pos, None
        q, dq = d.qpos[self._qadr], d.qvel[self._vadr]
        fresh = cmd is not None and now - cmd[1] <= self.cmd_timeout_ns
        kd_implicit: np.ndarray | float
        if cmd is not None and fresh and not self.estopped:
            c = cmd[0]
            self.hand_state += self.hand_alpha * (c.hand_cmd - self.hand_state)
            self.damping = bool(c.flags & CMD_FLAG_DAMPING)
            if self.damping and not c.kp.any():  # a damping command: its kd as joint damping
                tau, kd_implicit = c.tau + c.kd * c.dq, c.kd
            else:
                tau, kd_implicit = c.tau + c.kp * (c.q - q) + c.kd * (c.dq - dq), 0.0
        else:
            tau, kd_implicit = np.zeros(len(JOINT_NAMES)), self.damping_kd
            self.damping = True
        self._set_damping(kd_implicit)
        d.ctrl[self._act] = np.clip(tau, -self._effort, self._effort)
        held = self.held(now)
        mujoco.mj_step(self.model, d)
        if held:  # the gantry: pelvis pinned at its start pose, at rest
            d.qpos[:7], d.qvel[:6] = self._hold_pose, 0.0
            mujoco.mj_forward(self.model, d)

    def _set_damping(self, kd: np.ndarray | float) -> None:
        kd = np.broadcast_to(np.asarray(kd, dtype=np.float64), self._damping_kd.shape)
        if not np.array_equal(kd, self._damping_kd):
            self._damping_kd = kd.copy()
            self.model.dof_damping[self._vadr] = self._damping_kd

    def state(self, seq: int) -> StateMsg:
        """The current state as a protocol message with sequence number ``seq``."""
        d = self.data
        flags = STATE_FLAG_DAMPING if self.damping else 0
        pose = np.r_[np.zeros(3), 1.0, 0.0, 0.0, 0.0]
        if self._object >= 0:
            flags |= STATE_FLAG_OBJECT_VALID
            pose = self._object_in_pelvis()
        return StateMsg(
            seq=seq,
            flags=flags,
            q=d.qpos[self._qadr].copy(),
            dq=d.qvel[self._vadr].copy(),
            tau_est=d.actuator_force[self._act] - self._damping_kd * d.qvel[self._vadr],
            imu_quat=d.sensordata[self._quat].copy(),
            gyro=d.sensordata[self._gyro].copy(),
            accel=d.sensordata[self._accel].copy(),
            hand_state=self.hand_state.copy(),
            object_pose=pose,
        )

    def _object_in_pelvis(self) -> np.ndarray:
        d, p, o = self.data, self._pelvis, self._object
        R_world_pelvis = d.xmat[p].reshape(3, 3)
        pos = R_world_pelvis.T @ (d.xpos[o] - d.xpos[p])
        q_pelvis_world, quat = np.zeros(4), np.zeros(4)
        mujoco.mju_negQuat(q_pelvis_world, d.xquat[p])
        mujoco.mju_mulQuat(quat, q_pelvis_world, d.xquat[o])
        return np.r_[pos, quat]


class VideoRecorder:
    """Offscreen video of a :class:`SimRobot` run as an animated GIF (Pillow).

    The real-time loop only copies ``qpos`` at the video rate (:meth:`capture`); the frames are
    rendered after the run (:meth:`close`), so rendering (software GL on a headless machine: far
    slower than real time) never delays a physics step.
    """

    def __init__(
        self, sim: SimRobot, path: Path, fps: float = 25.0, size: tuple[int, int] = (320, 240)
    ) -> None:
        """Prepare to record ``sim`` at ``fps`` into ``path`` (``.gif``)."""
        if path.suffix.lower() != ".gif":
            raise InvalidInput("video", f"{path.name}: only .gif is supported (Pillow; no ffmpeg dependency)")
        self.sim, self.path, self.fps, self.size = sim, path, fps, size
        self.snapshots: list[np.ndarray] = []
        self._next_ns: int | None = None

    def capture(self, now_ns: int) -> None:
        """Keep a copy of the pose if a video frame is due."""
        if self._next_ns is None or now_ns >= self._next_ns:
            self.snapshots.append(self.sim.data.qpos.copy())
            self._next_ns = now_ns + round(1e9 / self.fps)

    def close(self) -> Path | None:
        """Render the captured poses and write the GIF; returns its path (None with no frames)."""
        if not self.snapshots:
            return None
        return render_gif(self.sim.model, self.snapshots, self.path, fps=self.fps, size=self.size)
