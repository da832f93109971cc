"""Heavy dependencies are imported where they are used, not by every command on its way in:
importing a module, or building a command's options (``--help``), leaves torch and
scipy.stats unloaded (together seconds of start-up; ``bench/startup.py``).

Checked in a fresh interpreter, since this one has imported everything already."""

import subprocess
import sys

import pytest

PROBES = {
    "the console script": "import reconvla_ur5.cli",
    "the episode metrics": "import reconvla_ur5.reliability.metrics",
    "the reliability package": "import reconvla_ur5.reliability as r; r.MODES; r.metrics",
    "run's options (run --help)": "import argparse; from reconvla_ur5.jobs import run; "
                                  "run.add_arguments(argparse.ArgumentParser())",
    "the report command": "import reconvla_ur5.jobs.report",
}
HEAVY = ("torch", "scipy.stats", "matplotlib", "lerobot", "ray")


@pytest.mark.parametrize("code", PROBES.values(), ids=PROBES.keys())
def test_importing_leaves_the_heavy_dependencies_unloaded(code):
    check = f"import sys\n{code}\nprint(' '.join(m for m in {HEAVY!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True, check=True).stdout
    assert out.split() == [], f"{code!r} imported {out.split()}"
