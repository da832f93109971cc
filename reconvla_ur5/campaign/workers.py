"""Set-up shared by the processes that run trials and evaluation episodes."""

from __future__ import annotations

import ctypes
import signal
import sys


def init_worker_process(*, die_with_parent: bool = True) -> None:
    """With ``die_with_parent``, SIGKILL when the parent dies (PR_SET_PDEATHSIG), so a
    SIGKILLed campaign leaves no orphan writing. (Torch's threads, for a torch policy, are
    pinned where the policy is loaded: ``control.build.load_policy``.)"""
    if die_with_parent and sys.platform.startswith("linux"):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # 1 = PR_SET_PDEATHSIG
