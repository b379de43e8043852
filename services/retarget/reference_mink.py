"""Per-frame differential-IK retargeting with ``mink``: the reference ``dreamctl bench retarget`` runs.

The approach GMR uses (Ze et al. 2025, "General Motion Retargeting"): for every frame, position
tasks pull the robot frames of the 13 retargeting correspondences
(``protos.embodiment.RETARGET_CORRESPONDENCES``) onto the scaled human joints, a posture task
resolves redundancy towards the nominal pose, and a few QP steps of differential IK
(``mink.solve_ik``) under joint limits are taken, warm-started from the previous frame's solution.

Our additions for a like-for-like comparison with ``services.retarget.retargeter``: the waist roll
and pitch are frozen (27-DoF mode, a ``DofFreezingTask`` equality constraint), and joint speeds
are limited *per frame* (``_FrameVelocityLimit``: ``|q_t − q_{t−1}| ≤ v_max / fps`` for the URDF
limits) — mink's own ``VelocityLimit`` bounds each solver step, not the frame-to-frame change.
The first frame is warm-started like ours: root at the scaled pelvis, heading from hips and
shoulders, joints at the nominal pose. No floor or contact handling (GMR has none either).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import mink
import mujoco
import numpy as np

from protos import embodiment as emb
from protos.rotations import mat_to_quat_np, rot_z_np

__all__ = ["MinkReference", "MinkReferenceConfig", "MinkSolution"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MinkReferenceConfig:
    """Settings of the per-frame IK reference (defaults: GMR's solver, tuned lightly on demo clips)."""

    iterations: int = 10
    """``solve_ik`` steps per frame (GMR: up to 10)."""
    min_improvement_m: float = 0.0
    """Stop a frame's iterations early when the summed position error improves by less than
    this, m (GMR uses 1e-3); 0 always runs ``iterations`` steps."""
    position_cost: float = 1.0
    """Cost of every frame task's position error (orientation cost is 0)."""
    posture_cost: float = 0.01
    """Cost of the posture task towards the nominal (27-DoF ``knees_bent``) pose (of 0.001-0.02,
    the value with the lowest keypoint error and skating on the climbing demo clip seq_0)."""
    damping: float = 1e-3
    """Levenberg-Marquardt damping of ``solve_ik`` on every DoF."""
    solver: str = "daqp"
    """QP backend (``qpsolvers`` name); daqp is GMR's choice."""
    limit_gain: float = 0.95
    """``ConfigurationLimit`` gain: the share of the distance to a limit one step may take."""
    velocity_limit: bool = True
    """Bound each joint's frame-to-frame change by its URDF speed limit / fps."""
    lock_waist: bool = True
    """27-DoF mode: waist roll and pitch frozen at zero."""


@dataclass(frozen=True)
class MinkSolution:
    """A solved clip.

    Attributes:
        root_pos: (T, 3) pelvis positions, m.
        root_quat: (T, 4) pelvis orientations, w, x, y, z.
        joint_pos: (T, 29) joint angles in ``protos.embodiment.JOINT_NAMES`` order, rad.
        iterations: (T,) ``solve_ik`` steps taken per frame.
    """

    root_pos: np.ndarray
    root_quat: np.ndarray
    joint_pos: np.ndarray
    iterations: np.ndarray


class _FrameVelocityLimit(mink.Limit):
    """``q_prev − v_max/fps ≤ q + Δq ≤ q_prev + v_max/fps`` on the hinge DoFs (a box, as ``Δq`` rows)."""

    def __init__(self, dof_index: np.ndarray, qpos_index: np.ndarray, max_step: np.ndarray, nv: int) -> None:
        self._qpos_index = qpos_index
        self._max_step = max_step
        self._prev: np.ndarray | None = None
        P = np.zeros((len(dof_index), nv))
        P[np.arange(len(dof_index)), dof_index] = 1.0
        self._G = np.concatenate([P, -P])

    def set_previous(self, qpos: np.ndarray | None) -> None:
        """Anchor the box at the previous frame's joint angles (None: no bound, the first frame)."""
        self._prev = None if qpos is None else qpos[self._qpos_index].copy()

    def compute_qp_inequalities(self, configuration: mink.Configuration, dt: float) -> mink.Constraint:
        """Rows ``G Δq ≤ h`` of the box around the previous frame (``dt`` is unused)."""
        del dt
        if self._prev is None:
            return mink.Constraint()
        q = configuration.q[self._qpos_index]
        upper = np.maximum(self._prev + self._max_step - q, 0.0)
        lower = np.maximum(q - (self._prev - self._max_step), 0.0)
        return mink.Constraint(G=self._G, h=np.concatenate([upper, lower]))


class MinkReference:
    """Per-frame mink IK on the G1 MJX model (free-floating root); reuse one instance per process."""

    def __init__(self, config: MinkReferenceConfig | None = None) -> None:
        self.config = cfg = config or MinkReferenceConfig()
        model = emb.load_model("mjx")
        self.model = model
        self.configuration = mink.Configuration(model)
        g = emb.g1()
        jids = [model.joint(n).id for n in emb.JOINT_NAMES]
        self._qpos_index = np.array([model.jnt_qposadr[j] for j in jids])
        dof_index = np.array([model.jnt_dofadr[j] for j in jids])
        self._q_nominal = g.lock_waist(g.default_pos) if cfg.lock_waist else g.default_pos.copy()
        self.tasks: list[mink.FrameTask] = []
        for _, frame in emb.RETARGET_CORRESPONDENCES:
            kind = "body" if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, frame) >= 0 else "site"
            self.tasks.append(
                mink.FrameTask(frame, kind, position_cost=cfg.position_cost, orientation_cost=0.0)
            )
        self.posture = mink.PostureTask(model, cost=cfg.posture_cost)
        self.posture.set_target(self._qpos(np.zeros(3), np.array([1.0, 0, 0, 0]), self._q_nominal))
        self.limits: list[mink.Limit] = [mink.ConfigurationLimit(model, gain=cfg.limit_gain)]
        self._velocity: _FrameVelocityLimit | None = None
        self._fps = 0.0
        self._dof_index = dof_index
        self.constraints: list[mink.Task] = []
        if cfg.lock_waist:
            locked = [int(dof_index[emb.JOINT_NAMES.index(n)]) for n in emb.LOCKED_WAIST_JOINTS]
            self.constraints.append(mink.DofFreezingTask(model, dof_indices=locked))

    def _qpos(self, root_pos: np.ndarray, root_quat: np.ndarray, q: np.ndarray) -> np.ndarray:
        qpos = self.model.qpos0.copy()
        qpos[:3] = root_pos
        qpos[3:7] = root_quat
        qpos[self._qpos_index] = q
        return qpos

    def _limits_for(self, fps: float) -> list[mink.Limit]:
        if not self.config.velocity_limit:
            return self.limits
        if self._velocity is None or self._fps != fps:
            step = np.asarray(emb.VELOCITY_LIMITS) / fps
            self._velocity = _FrameVelocityLimit(self._dof_index, self._qpos_index, step, self.model.nv)
            self._fps = fps
        return [*self.limits, self._velocity]

    def _error(self) -> float:
        return float(sum(np.linalg.norm(t.compute_error(self.configuration)[:3]) for t in self.tasks))

    def retarget(self, targets: np.ndarray, fps: float) -> MinkSolution:
        """Solve a clip frame by frame.

        Args:
            targets: (T, 13, 3) scaled human joints in ``RETARGET_CORRESPONDENCES`` order, world
                frame (z up, floor z = 0), m.
            fps: Frame rate of ``targets``, Hz (for the per-frame velocity limit).

        Returns:
            The trajectory and the steps taken per frame.
        """
        targets = np.asarray(targets, dtype=np.float64)
        K = len(emb.RETARGET_CORRESPONDENCES)
        if targets.ndim != 3 or targets.shape[1:] != (K, 3):
            raise ValueError(f"targets: expected (T, {K}, 3), got {targets.shape}")
        cfg = self.config
        conf = self.configuration
        limits = self._limits_for(fps)
        left = (targets[0, 1] - targets[0, 2]) + (targets[0, 7] - targets[0, 8])
        yaw = float(np.arctan2(-left[0], left[1]))
        conf.update(self._qpos(targets[0, 0], mat_to_quat_np(rot_z_np(np.array(yaw))), self._q_nominal))
        if self._velocity is not None:
            self._velocity.set_previous(None)
        T = targets.shape[0]
        qpos_out = np.empty((T, self.model.nq))
        steps = np.zeros(T, np.int64)
        dt = 1.0 / fps
        for t in range(T):
            for task, p in zip(self.tasks, targets[t], strict=True):
                task.set_target(mink.SE3.from_translation(p))
            prev_err = self._error() if cfg.min_improvement_m > 0 else 0.0
            for _ in range(cfg.iterations):
                vel = mink.solve_ik(
                    conf,
                    [*self.tasks, self.posture],
                    dt,
                    cfg.solver,
                    damping=cfg.damping,
                    limits=limits,
                    constraints=self.constraints,
                )
                conf.integrate_inplace(vel, dt)
                steps[t] += 1
                if cfg.min_improvement_m > 0:
                    err = self._error()
                    if prev_err - err < cfg.min_improvement_m:
                        break
                    prev_err = err
            qpos_out[t] = conf.q
            if self._velocity is not None:
                self._velocity.set_previous(conf.q)
        quat = qpos_out[:, 3:7] / np.linalg.norm(qpos_out[:, 3:7], axis=-1, keepdims=True)
        return MinkSolution(
            root_pos=qpos_out[:, :3].copy(),
            root_quat=quat,
            joint_pos=qpos_out[:, self._qpos_index].copy(),
            iterations=steps,
        )
