"""``serve-policy`` whose policy goes wrong after a number of decisions: a policy server
process that answers with NaN candidates, or whose policy raises, for the fault tests.

::

    .venv/bin/python tests/support/faulty_policy_server.py --config CELL.toml --host H --port P \\
        --fault nan --after 2

Everything but the policy's ``sample`` is ``serve-policy``'s own (:class:`PolicyServer`, the
same ready line), so the robot side sees a real server over a real socket.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

import numpy as np

from reconvla_ur5.jobs.serve_policy import READY_LINE
from reconvla_ur5.policy.protocol import Candidates


class Faulty:
    """``policy`` until ``after`` decisions have been answered, then NaN or an exception."""

    def __init__(self, policy, fault: str, after: int):
        self._policy, self.fault, self.after, self.calls = policy, fault, after, 0

    def sample(self, obs, k, generator):
        self.calls += 1
        cands = self._policy.sample(obs, k, generator)
        if self.calls <= self.after:
            return cands
        if self.fault == "raise":
            raise RuntimeError("injected fault: the policy raised")
        return Candidates(actions=np.full_like(cands.actions, np.nan), latents=np.full_like(cands.latents, np.nan),
                          timings_s=cands.timings_s)

    def __getattr__(self, name):
        return getattr(self._policy, name)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="tests/support/faulty_policy_server.py")
    parser.add_argument("--config", type=Path, required=True)
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--fault", choices=("nan", "raise"), required=True)
    parser.add_argument("--after", type=int, default=0, help="decisions answered normally first")
    args = parser.parse_args(argv)
    import torch

    from reconvla_ur5.control.build import load_policy
    from reconvla_ur5.control.config import load_config
    from reconvla_ur5.policy.remote.server import PolicyServer, policy_metadata

    torch.set_num_threads(1)
    cfg = load_config(args.config)
    policy = load_policy(cfg)
    server = PolicyServer(Faulty(policy, args.fault, args.after),
                          policy_metadata(policy, cfg.policy.kind, cfg.policy.checkpoint), host=args.host, port=args.port)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with server:
        print(f"{READY_LINE} on ws://{server.host}:{server.port}: faulty ({args.fault} after {args.after})", flush=True)
        while not stop.wait(0.5):
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
