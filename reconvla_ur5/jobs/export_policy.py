"""``reconvla-ur5 export-policy``: write a compact checkpoint's ONNX graphs, the ones the loop
samples through (:mod:`reconvla_ur5.policy.compact_onnx`); ``train-policy`` writes them itself.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="reconvla-ur5 export-policy", description=__doc__.splitlines()[0])
    p.add_argument("checkpoint", type=Path, nargs="+", help="compact checkpoint folder(s)")
    args = p.parse_args(argv)

    from reconvla_ur5.policy import compact_onnx
    from reconvla_ur5.policy.compact import CompactFlowPolicy

    for folder in args.checkpoint:
        try:
            policy = CompactFlowPolicy.from_checkpoint(folder, fast=False)
        except (FileNotFoundError, ValueError) as err:
            print(f"export-policy: {err}", file=sys.stderr)
            return 2
        try:
            paths = compact_onnx.export(policy, folder)
        except (OSError, RuntimeError) as err:  # an unwritable folder; a graph off the model
            print(f"export-policy: {folder}: {str(err).splitlines()[0]}", file=sys.stderr)
            return 1
        worst = compact_onnx.check(policy, compact_onnx.OnnxSampler(folder), seed=1)
        print(f"{folder}: wrote {', '.join(p.name for p in paths)} (largest difference from the "
              f"model {worst:.1e})")
    return 0
