"""dreamctl services (every service package imports ``protos`` first: see its GL default)."""

import protos as _protos  # noqa: F401  (sets the headless MuJoCo GL backend before mujoco loads)
