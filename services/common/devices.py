"""torch devices by name, checked before anything runs on them (issue 18).

Every service that runs torch takes a device string — ``cpu`` (the default everywhere),
``cuda`` or ``cuda:N`` — from a setting, a CLI option or a request field. :data:`DEVICE_PATTERN`
validates its form without importing torch (pydantic settings and request models use it);
:func:`torch_device` turns it into a ``torch.device`` and refuses one this machine does not have,
naming the field, so a bad device is a 4xx / exit code 2 and never a crash inside a job.
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING

from protos.api import DEVICE_PATTERN
from protos.errors import InvalidInput

if TYPE_CHECKING:  # pragma: no cover
    import torch

__all__ = ["DEVICE_PATTERN", "autocast", "torch_device"]


def torch_device(spec: str, field: str = "device") -> torch.device:
    """The torch device ``spec`` names, if this process can use it.

    Args:
        spec: ``cpu``, ``cuda`` or ``cuda:N``.
        field: Name of the option or field it came from (for the error).

    Raises:
        InvalidInput: a malformed name, CUDA on a machine or torch build without it, or a GPU
            index past the visible ones.
    """
    import torch

    if not isinstance(spec, str) or not re.match(DEVICE_PATTERN, spec):
        raise InvalidInput(field, f"expected cpu, cuda or cuda:N, got {spec!r}")
    try:
        device = torch.device(spec)
    except RuntimeError as exc:  # a form the pattern admits but torch does not
        raise InvalidInput(field, f"not a torch device: {spec!r} ({exc})") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise InvalidInput(
                field, f"{spec!r} asked for, but this torch build or machine has no CUDA device"
            )
        count = torch.cuda.device_count()
        if device.index is not None and device.index >= count:
            raise InvalidInput(field, f"{spec!r} asked for, but only {count} CUDA device(s) are visible")
    return device


def autocast(device: torch.device, enabled: bool) -> torch.autocast:
    """bf16 autocast on ``device`` when ``enabled``.

    For transformer forwards only; losses, guidance gradients and optimiser state stay float32.
    """
    import torch

    return torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=enabled)
