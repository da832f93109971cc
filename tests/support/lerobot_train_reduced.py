"""LeRobot's ``lerobot-train`` on a reduced π0 (``reconvla_ur5/policy/pi0_reduced.py``), for tests.

::

    python tests/support/lerobot_train_reduced.py BASE_CHECKPOINT [lerobot-train flags ...]

A reduced π0 has sizes that LeRobot's ``PI0Config`` cannot name (only ``gemma_2b`` /
``gemma_300m``). This process runs LeRobot's own entry point,
``lerobot.scripts.lerobot_train.main``, with the flags after ``BASE_CHECKPOINT`` and with
``pi0_arch.pi0_architecture`` in force, so ``make_policy`` builds the sizes recorded in
``BASE_CHECKPOINT/reconvla_pi0_arch.json``; afterwards it copies that file into every
``checkpoints/*/pretrained_model`` LeRobot wrote, so ``load_pi0`` rebuilds the same sizes.
Nothing else of the trainer changes. A full-size π0 needs none of this: plain
``lerobot-train`` (docs/finetune-pi0.md).
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

from lerobot.configs import parser
from lerobot.scripts import lerobot_train

from reconvla_ur5.policy.pi0_arch import (
    ARCH_FILENAME,
    pi0_architecture,
    read_architecture,
)


def main(argv: list[str]) -> int:
    base, flags = Path(argv[0]), argv[1:]
    arch = read_architecture(base)
    if arch is None:
        raise SystemExit(f"{base / ARCH_FILENAME}: missing; this runner is for reduced π0 checkpoints")
    sys.argv = ["lerobot-train", *flags]
    with pi0_architecture(arch):
        lerobot_train.main()
    output_dir = Path(parser.parse_arg("output_dir"))
    for pretrained in sorted(output_dir.glob("checkpoints/*/pretrained_model")):
        shutil.copy2(base / ARCH_FILENAME, pretrained / ARCH_FILENAME)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
