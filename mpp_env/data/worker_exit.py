"""Worker processes that end when their parent dies (`exit_with_parent`).

A parent killed with SIGKILL runs no cleanup, so its multiprocessing workers would block forever on
their queues (and keep the resource tracker alive, since they hold its pipe). Linux sends the worker
SIGKILL through prctl(PR_SET_PDEATHSIG); a daemon thread polling the parent pid covers other systems.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
PARENT_POLL_S = 0.5


def _arm_parent_death_signal() -> bool:
    """Linux: have the kernel SIGKILL this process when its parent dies; False where unavailable."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _watch_parent(parent_pid: int, poll_s: float) -> None:
    while os.getppid() == parent_pid:
        time.sleep(poll_s)
    os._exit(1)  # the parent is gone: nobody reads what this worker would produce


def exit_with_parent(parent_pid: int, poll_s: float = PARENT_POLL_S) -> None:
    """Call first thing in a worker: it exits (status 1, or SIGKILL) within `poll_s` of `parent_pid` dying."""
    _arm_parent_death_signal()
    if os.getppid() != parent_pid:  # the parent died before the signal was armed
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent_pid, poll_s), name="exit-with-parent", daemon=True).start()
