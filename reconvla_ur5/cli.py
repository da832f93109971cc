"""``reconvla-ur5``: one console script, one sub-command per job.

Each sub-command is a thin module of :mod:`reconvla_ur5.jobs`; this file only maps names to
``module:function`` and imports lazily, so ``reconvla-ur5 --help`` stays fast and a job
never pays for another job's imports. Each target takes ``argv`` (a list of strings) and
returns an exit code.
"""

from __future__ import annotations

import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("reconvla_ur5.jobs.demo:main",
             "one episode on the twin with the shipped sim policy, in cqr mode"),
    "run": ("reconvla_ur5.jobs.run:main", "run episodes on the twin or a UR5"),
    "record-demos": ("reconvla_ur5.jobs.record_demos:main",
                     "record scripted-expert demonstrations on the twin"),
    "train-policy": ("reconvla_ur5.jobs.train_policy:main", "train the compact sim policy"),
    "export-policy": ("reconvla_ur5.jobs.export_policy:main",
                      "write a compact checkpoint's ONNX graphs (train-policy does it itself)"),
    "evaluate-policy": ("reconvla_ur5.jobs.evaluate_policy:main",
                        "closed-loop success of policy checkpoints on the twin; keep the best"),
    "serve-policy": ("reconvla_ur5.jobs.serve_policy:main",
                     "serve the configured policy over websockets (the GPU host of a remote split)"),
    "twin-server": ("reconvla_ur5.jobs.twin_server:main",
                    "serve the twin over RTDE, dashboard and script ports"),
    "calibrate": ("reconvla_ur5.jobs.calibrate:main",
                  "calibrate cqr (quantile model + conformal offset) or smd (statistics + threshold)"),
    "stats-demo": ("reconvla_ur5.jobs.stats_demo:main",
                   "CQR and SMD on synthetic data with known answers"),
    "campaign": ("reconvla_ur5.jobs.campaign:main", "run a trial campaign (spec file) on the twin, resumable"),
    "report": ("reconvla_ur5.jobs.report:main", "tables and plots of a campaign folder"),
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: reconvla-ur5 COMMAND [options]\n\ncommands:")
        for name, (_, summary) in COMMANDS.items():
            print(f"  {name:<14} {summary}")
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"reconvla-ur5: unknown command {name!r}; valid: {', '.join(COMMANDS)}",
              file=sys.stderr)
        return 2
    module, func = COMMANDS[name][0].split(":")
    return int(getattr(importlib.import_module(module), func)(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
