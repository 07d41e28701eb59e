"""A description of the machine a benchmark ran on, printed and stored with its figures."""

from __future__ import annotations

import os
import platform


def machine_info() -> dict:
    cpu_model = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            for line in cpuinfo:
                if line.startswith("model name"):
                    cpu_model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    memory_gib = None
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemTotal"):
                    memory_gib = round(int(line.split()[1]) / 1024**2, 1)
                    break
    except OSError:
        pass
    return {
        "hostname": platform.node(),
        "cpu": cpu_model,
        "cores": os.cpu_count(),
        "memory_gib": memory_gib,
        "os": platform.platform(),
        "python": platform.python_version(),
    }


def usable_cores() -> int:
    """The cores this process may run on (a `taskset` or cgroup CPU list counts, not the
    machine's total): how many single-threaded workers keep it busy without oversubscribing."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def torch_threads(requested: int) -> int:
    """The torch thread count of a `--threads` value, one meaning in every subcommand: 0 is
    every core this process may use (`usable_cores`)."""
    if requested < 0:
        raise ValueError(f"--threads must be >= 0 (0: every core), got {requested}")
    return requested or usable_cores()


def machine_line() -> str:
    info = machine_info()
    return (
        f"machine: {info['cpu']}, {info['cores']} cores, {info['memory_gib']} GiB, "
        f"{info['os']}, Python {info['python']}"
    )
