"""Set-up shared by the processes that run trials and evaluation episodes."""

from __future__ import annotations

import ctypes
import signal
import sys


def init_worker_process(*, die_with_parent: bool = True) -> None:
    """One torch thread (tiny models on shared CPUs: threads contend, docs/conventions.md)
    and, with ``die_with_parent``, SIGKILL when the parent dies (PR_SET_PDEATHSIG), so a
    SIGKILLed campaign leaves no orphan writing."""
    if die_with_parent and sys.platform.startswith("linux"):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # 1 = PR_SET_PDEATHSIG
    import torch

    torch.set_num_threads(1)
