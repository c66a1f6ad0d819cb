"""What `serve --workers N`'s parent tells its worker processes (environment names), and how a worker
goes down with its parent: a SIGKILLed parent must not leave workers serving its port (crash semantics
as with one process: whatever was acknowledged is committed, nothing else runs on)."""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import signal
import sys

log = logging.getLogger(__name__)

WORKER_DIR_ENV = "_RDSS_WORKER_DIR"  # the directory of the workers' fan-out sockets (not a setting)
PARENT_PID_ENV = "_RDSS_PARENT_PID"
PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent() -> None:
    """Linux: the kernel sends this worker SIGKILL when its parent exits (prctl PR_SET_PDEATHSIG); a
    parent already gone by now (the race before the prctl) ends the worker at once."""
    expected = os.environ.get(PARENT_PID_ENV)
    if not sys.platform.startswith("linux") or expected is None:
        return
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
        log.warning(
            "prctl(PR_SET_PDEATHSIG) failed (errno %d): this worker may outlive its parent",
            ctypes.get_errno(),
        )
    if os.getppid() != int(expected):
        os._exit(1)  # the parent died before the prctl: nothing to shut down yet
