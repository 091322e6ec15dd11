"""Import the built kalm_msgs interfaces, or fail with one line that says how to fix it."""

from __future__ import annotations

import importlib
from types import ModuleType

FIX = "run `make setup` (builds ros2_ws) and `source scripts/env.sh` (puts ros2_ws/install on the paths)"


def require_interfaces() -> list[ModuleType]:
    modules = []
    for name in ("kalm_msgs.msg", "kalm_msgs.srv", "kalm_msgs.action"):
        try:
            modules.append(importlib.import_module(name))
        except ImportError as exc:
            raise ImportError(f"the kalm_msgs interfaces are not built or not on the path ({exc}): {FIX}") from None
    return modules
