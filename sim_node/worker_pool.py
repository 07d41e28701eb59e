"""Process pools whose workers end with the process that started them.

Why: a pool's workers are separate processes; when its parent is killed (SIGTERM, SIGKILL)
they would otherwise finish their current task, a batch of episodes that can take minutes, on
a core nobody asked for. On Linux each worker asks the kernel for SIGTERM when its parent goes
(prctl PR_SET_PDEATHSIG) and checks that the parent has not already gone."""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor

_PR_SET_PDEATHSIG = 1


def _end_with_parent(parent: int, initializer: Callable[..., None] | None,
                     initargs: tuple) -> None:
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() != parent:  # the parent went before the request was made
            os._exit(1)
    if initializer is not None:
        initializer(*initargs)


def spawn_pool(workers: int, initializer: Callable[..., None] | None = None,
               initargs: tuple = ()) -> ProcessPoolExecutor:
    """`workers` spawned processes (not forked: the parent may hold threads and torch state),
    each running `initializer(*initargs)` first."""
    return ProcessPoolExecutor(max_workers=workers,
                               mp_context=multiprocessing.get_context("spawn"),
                               initializer=_end_with_parent,
                               initargs=(os.getpid(), initializer, initargs))
