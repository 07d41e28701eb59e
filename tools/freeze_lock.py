"""Print a pip lock of this venv without the metadata ROS wheels embed for inner packages.

The ros-* wheels carry egg-info for the Python packages inside them (rclpy, std_msgs, ...);
`pip freeze` lists those as if they were distributions, but no registry has them.  Only
distributions that pip itself installed (an INSTALLER file) go into the lock.
"""

from __future__ import annotations

import re
from importlib.metadata import distributions


def main() -> None:
    pins: dict[str, str] = {}
    for dist in distributions():
        installer = (dist.read_text("INSTALLER") or "").strip()
        name = dist.metadata["Name"]
        if installer != "pip" or name is None or name.lower() in {"pip", "hrmr-navi"}:
            continue
        # torch's local CPU build is picked by `torch==2.13.0`; the +cpu label is not needed.
        pins[name.lower()] = re.sub(r"\+cpu$", "", dist.version)
    for name in sorted(pins):
        print(f"{name}=={pins[name]}")


if __name__ == "__main__":
    main()
