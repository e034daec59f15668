"""Process-wide settings, applied once where a process starts: torch's arithmetic, and
the end of a child process with its parent."""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import sys

log = logging.getLogger(__name__)


def flush_denormals(on: bool = True) -> None:
    """Treat denormal floats as zero (``on``) in this thread and every thread it starts.

    Measured: a stage-1 training step of the partly trained model took 1.25 s with
    denormals (the gradients of sharp attention) and 0.57 s without, on this CPU. Worker
    threads inherit the floating-point environment when they are created, so this must
    run before the first parallel torch operation. ``on=False`` restores IEEE arithmetic
    in this thread (threads already started keep the setting they inherited).
    """
    import torch

    torch.set_flush_denormal(on)


_PR_SET_PDEATHSIG = 1   # from <linux/prctl.h>
# `cosim sweep` sets it to its PID for each point's `cosim run`, which then ends with it.
END_WITH_PARENT_ENV = "COSIM_END_WITH_PARENT"


def end_with_parent(parent: int, sig: int = signal.SIGKILL) -> None:
    """Have this process sent ``sig`` when its parent (PID ``parent``) dies (Linux only;
    elsewhere a no-op). Called first thing in a child: a parent that died before the
    call is caught by the PID check, since the child then has a new parent. (Linux
    signals the death of the parent's thread that started the child: here always a
    main thread.)"""
    if not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
        log.warning("prctl(PR_SET_PDEATHSIG) failed: %s", os.strerror(ctypes.get_errno()))
    if os.getppid() != parent:
        os.kill(os.getpid(), sig)
