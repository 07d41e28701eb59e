"""Rewrite the wheel builder's Python paths in the ROS wheels' CMake exports to this venv's.

The ros-jazzy-* wheels were built under /opt/python/cp311-cp311; their CMake export files
name that interpreter's include dir and numpy include dir.  Any message package that depends
on another message package then fails CMake's generate step ("includes non-existent path").
This touches only files under the venv and is idempotent.
"""

from __future__ import annotations

import sys
import sysconfig
from pathlib import Path

import numpy

BUILDER_PYTHON_INCLUDE = "/opt/python/cp311-cp311/include/python3.11"
BUILDER_NUMPY_INCLUDE = "/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include"


def main() -> int:
    venv = Path(sys.prefix)
    replacements = {
        BUILDER_NUMPY_INCLUDE: numpy.get_include(),
        BUILDER_PYTHON_INCLUDE: sysconfig.get_paths()["include"],
    }
    patched = 0
    for cmake_file in sorted((venv / "share").glob("*/cmake/*.cmake")):
        text = cmake_file.read_text()
        new_text = text
        for old, new in replacements.items():
            new_text = new_text.replace(old, new)
        if new_text != text:
            tmp = cmake_file.with_suffix(".cmake.tmp")
            tmp.write_text(new_text)
            tmp.replace(cmake_file)
            patched += 1
    print(f"fix_ros_cmake_paths: patched {patched} CMake file(s) under {venv / 'share'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
