"""Point the ROS wheels' CMake exports at this interpreter's include dirs (see docs/architecture.md).

The ros-jazzy wheels were built on a manylinux image; their `*__rosidl_generator_pyExport.cmake` files carry that
machine's Python and numpy include directories, and CMake's generate step fails on them. Idempotent.
"""

from __future__ import annotations

import re
import sys
import sysconfig
from pathlib import Path

import numpy

FOREIGN_PYTHON = re.compile(r"/opt/python/cp\d+-cp\d+/include/python3\.\d+")
FOREIGN_NUMPY = re.compile(r"/opt/python/cp\d+-cp\d+/lib/python3\.\d+/site-packages/numpy/_core/include")


def fix_exports(prefix: Path) -> int:
    python_include = sysconfig.get_paths()["include"]
    numpy_include = numpy.get_include()
    changed = 0
    for export in prefix.glob("share/*/cmake/*__rosidl_generator_pyExport.cmake"):
        text = export.read_text()
        fixed = FOREIGN_NUMPY.sub(numpy_include, FOREIGN_PYTHON.sub(python_include, text))
        if fixed != text:
            export.write_text(fixed)
            changed += 1
    return changed


if __name__ == "__main__":
    prefix = Path(sys.argv[1] if len(sys.argv) > 1 else sys.prefix)
    print(f"fixed {fix_exports(prefix)} CMake export file(s) under {prefix}")
