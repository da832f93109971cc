"""``reconvla-ur5 serve-policy``: serve the configured policy over websockets to robot PCs.

::

    reconvla-ur5 serve-policy --config configs/sim.toml                  # ws://127.0.0.1:8765
    reconvla-ur5 serve-policy --config cell.toml --host 0.0.0.0 --token "$(cat ~/.policy-token)"

The policy is the configuration's ``[policy]`` (a π0 checkpoint folder or the compact sim
policy), loaded once; each robot connects with ``[policy] kind = "remote"``
(docs/remote-policy.md). Loopback by default; any other bind needs ``--token``. Serves until
SIGINT / SIGTERM; prints one ready line with the address and the checkpoint's sha256.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path

READY_LINE = "policy-server ready"


def main(argv: list[str]) -> int:
    from reconvla_ur5.control.config import DEFAULT_CONFIG

    parser = argparse.ArgumentParser(prog="reconvla-ur5 serve-policy", description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="configuration whose [policy] is served")
    parser.add_argument("--host", default="127.0.0.1", help="bind address (default loopback; others need --token)")
    parser.add_argument("--port", type=int, default=8765, help="port (0: any free port)")
    parser.add_argument("--token", help="client token (>= 8 characters): required for a non-loopback bind")
    parser.add_argument("--max-message-mb", type=float, default=16.0, help="largest message accepted (MiB)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (a GPU host may want more)")
    parser.add_argument("--log-level", default="warning", choices=("debug", "info", "warning", "error"))
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="policy-server %(levelname)s: %(message)s")
    try:
        if not 0 <= args.port <= 65535:
            raise ValueError(f"--port: expected 0..65535, got {args.port}")
        if not (0 < args.max_message_mb <= 1024):
            raise ValueError(f"--max-message-mb: expected (0, 1024], got {args.max_message_mb}")
        if args.threads < 1:
            raise ValueError(f"--threads: expected a positive integer, got {args.threads}")
        from reconvla_ur5.access import require_token_for

        require_token_for(args.host, args.token, what="policy server", flag="--token", noun="a client token")
        import torch

        from reconvla_ur5.control.build import load_policy
        from reconvla_ur5.control.config import load_config
        from reconvla_ur5.policy.remote.server import PolicyServer, policy_metadata

        torch.set_num_threads(args.threads)
        cfg = load_config(args.config)
        if cfg.policy.kind == "remote":
            raise ValueError(f"{cfg.source}: [policy] kind = \"remote\": serve a checkpoint (compact or pi0), "
                             f"not another server")
        policy = load_policy(cfg)
        server = PolicyServer(policy, policy_metadata(policy, cfg.policy.kind, cfg.policy.checkpoint),
                              host=args.host, port=args.port, token=args.token,
                              max_message_bytes=int(args.max_message_mb * 2**20))
    except (ValueError, FileNotFoundError, OSError) as err:
        print(f"reconvla-ur5 serve-policy: {err}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with server:
        m = server.metadata
        print(f"{READY_LINE} on ws://{server.host}:{server.port}: {m.kind}, sha256 {m.checkpoint_sha256}, "
              f"K ≤ 256, chunk {m.chunk_size}, latent {m.latent_dim}, cameras {', '.join(m.cameras)}", flush=True)
        while not stop.wait(0.5):
            pass
    return 0
