"""A policy checkpoint folder, whichever kind it holds."""

from __future__ import annotations

import json
from pathlib import Path


def load_checkpoint(folder: Path):
    """The policy behind a checkpoint folder: the compact sim policy (its ``config.json``
    carries the compact format tag) or π0 (LeRobot's files); a clear error otherwise."""
    from reconvla_ur5.policy.compact import (
        CHECKPOINT_FORMAT,
        CONFIG_FILE,
        CompactFlowPolicy,
    )

    cfg = folder / CONFIG_FILE
    if not cfg.is_file():
        raise FileNotFoundError(f"{folder}: no policy checkpoint here (missing {CONFIG_FILE}); "
                                f"train one with `reconvla-ur5 train-policy` or pass --policy")
    try:
        fmt = json.loads(cfg.read_text()).get("format")
    except (ValueError, UnicodeDecodeError, AttributeError, RecursionError) as exc:  # also [[[[…]]]], 5000 digits
        raise ValueError(f"{cfg}: not a JSON object ({exc})") from None
    if fmt == CHECKPOINT_FORMAT:
        return CompactFlowPolicy.from_checkpoint(folder)
    from reconvla_ur5.policy.pi0 import load_pi0

    return load_pi0(folder)
