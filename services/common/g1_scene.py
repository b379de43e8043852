"""The G1 physics every simulation shares: trainer env, evaluation and sim robot.

One place for the facts that must not differ between where a policy is trained and where it is
run (issue 16): the model file, the physics rate, the locked waist, the actuators of the locked
joints, contact friction and the mass properties of resized boxes.

- **Physics rate**: :data:`PHYSICS_DT` (200 Hz, paper §III-C; mjlab's G1 uses 0.005 s).
- **Locked waist**: on the real G1 in the 27-DoF mode waist roll and pitch are mechanically
  locked (paper §III). Here each is held at 0 rad by a ``joint`` equality constraint
  (``lock_<joint>``, active by default, :data:`LOCK_SOLREF` / :data:`LOCK_SOLIMP`), and its
  actuator is given zero gain so no command drives it. The 29-joint ``qpos`` layout stays.
  A ``mujoco.rollout`` control vector with ``mjSTATE_EQ_ACTIVE`` overwrites every equality's
  activation each step: it must carry ``model.eq_active0`` for the lock equalities
  (:func:`lock_equalities` lists their ids).

MuJoCo is imported inside the functions (as in ``protos.embodiment``), so the CLI reads
:data:`PHYSICS_HZ` without loading it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from protos.embodiment import LOCKED_WAIST_JOINTS, load_spec

if TYPE_CHECKING:  # pragma: no cover
    import mujoco

__all__ = [
    "LOCK_SOLIMP",
    "LOCK_SOLREF",
    "PHYSICS_DT",
    "PHYSICS_HZ",
    "load_g1_scene_spec",
    "lock_equalities",
    "locked_actuators",
]

PHYSICS_DT = 0.005
"""Physics (and PD) step of every G1 simulation, s: 200 Hz (paper §III-C "200 Hz physics";
mjlab's G1 uses 0.005)."""
PHYSICS_HZ = 1.0 / PHYSICS_DT
""":data:`PHYSICS_DT` as a rate, Hz."""
LOCK_SOLREF = (2.0 * PHYSICS_DT, 1.0)
"""solref (time constant s, damping ratio) of the waist lock: the stiffest MuJoCo accepts at
:data:`PHYSICS_DT` (a time constant below two timesteps is clamped), critically damped."""
LOCK_SOLIMP = (0.99, 0.999, 0.001, 0.5, 2.0)
"""solimp of the waist lock: impedance 0.99–0.999 (MuJoCo's default 0.9–0.95 lets a constraint
give way by 5–10 % of the unconstrained acceleration)."""
LOCK_PREFIX = "lock_"


def load_g1_scene_spec(timestep: float = PHYSICS_DT) -> mujoco.MjSpec:
    """The Menagerie G1 on a flat floor (``scene_mjx.xml``) with the waist locked.

    Args:
        timestep: Physics step, s (default: :data:`PHYSICS_DT`).

    Returns:
        An editable spec: the extra URDF frames as sites (``protos.embodiment.load_spec``), the
        timestep set, and one active ``joint`` equality ``lock_<joint>`` per locked waist joint.
    """
    import mujoco

    spec = load_spec("mjx", scene=True)
    spec.option.timestep = timestep
    for name in LOCKED_WAIST_JOINTS:
        spec.add_equality(
            name=f"{LOCK_PREFIX}{name}",
            type=mujoco.mjtEq.mjEQ_JOINT,
            objtype=mujoco.mjtObj.mjOBJ_JOINT,
            name1=name,
            data=[0.0] * mujoco.mjNEQDATA,  # polycoef: q = qpos0 (0) + 0
            solref=list(LOCK_SOLREF),
            solimp=list(LOCK_SOLIMP),
            active=True,
        )
    return spec


def lock_equalities(model: mujoco.MjModel) -> np.ndarray:
    """Ids of the waist-lock equalities of a model built from :func:`load_g1_scene_spec`.

    Raises:
        ValueError: The model has no lock equality for one of the locked joints.
    """
    import mujoco

    ids = [
        mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, f"{LOCK_PREFIX}{n}")
        for n in LOCKED_WAIST_JOINTS
    ]
    if min(ids) < 0:
        raise ValueError("model has no waist-lock equalities (build it from load_g1_scene_spec)")
    return np.array(ids)


def locked_actuators(model: mujoco.MjModel) -> np.ndarray:
    """Actuator ids of the locked waist joints (to be given zero gain: no command drives them)."""
    import mujoco

    return np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in LOCKED_WAIST_JOINTS])
