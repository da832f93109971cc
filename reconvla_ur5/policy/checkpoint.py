"""A policy checkpoint folder, whichever kind it holds."""

from __future__ import annotations

import json
from pathlib import Path


def load_compact(folder: Path):
    """The compact policy of a checkpoint folder: ``OnnxCompactPolicy`` (ONNX Runtime, no torch)
    when the folder has exported graphs of its weights and ``RECONVLA_COMPACT_FAST`` allows the
    fast paths, else ``CompactFlowPolicy`` (torch: its traced graphs or eager modules)."""
    from reconvla_ur5.policy.compact_config import fast_default

    if fast_default()[0]:
        from reconvla_ur5.policy.compact_onnx import OnnxCompactPolicy

        policy = OnnxCompactPolicy.open(folder)
        if policy is not None:
            return policy
    from reconvla_ur5.policy.compact import CompactFlowPolicy

    return CompactFlowPolicy.from_checkpoint(folder)


def load_checkpoint(folder: Path):
    """The policy behind a checkpoint folder: the compact sim policy (its ``config.json``
    carries the compact format tag) or π0 (LeRobot's files); a clear error otherwise."""
    from reconvla_ur5.policy.compact_config import CHECKPOINT_FORMAT, CONFIG_FILE

    cfg = folder / CONFIG_FILE
    if not cfg.is_file():
        raise FileNotFoundError(f"{folder}: no policy checkpoint here (missing {CONFIG_FILE}); "
                                f"train one with `reconvla-ur5 train-policy` or pass --policy")
    try:
        fmt = json.loads(cfg.read_text()).get("format")
    except (ValueError, UnicodeDecodeError, AttributeError, RecursionError) as exc:  # also [[[[…]]]], 5000 digits
        raise ValueError(f"{cfg}: not a JSON object ({exc})") from None
    if fmt == CHECKPOINT_FORMAT:
        return load_compact(folder)
    from reconvla_ur5.policy.pi0 import load_pi0

    return load_pi0(folder)
