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


def test_a_run_imports_no_scipy_and_no_torch(tmp_path):
    """scipy.spatial (rotations) and scipy.linalg (SMD's triangular solve) were a third of a
    second of ``run``'s start-up, torch (CQR, the noise generator, the policy) 1.5–2 s: a whole
    episode on the twin, every import it makes listed by ``-X importtime``, needs none of them
    (the ONNX policy, CQR's numpy forward pass, ``SeededNoise``)."""
    cmd = [sys.executable, "-X", "importtime", "-m", "reconvla_ur5.cli", "run", "--episodes", "1",
           "--max-steps", "1", "--quiet", "--out", str(tmp_path / "run")]
    err = subprocess.run(cmd, capture_output=True, text=True, check=True).stderr
    imported = [line.rsplit("|", 1)[1].strip() for line in err.splitlines() if line.startswith("import time:")]
    assert "reconvla_ur5.reliability.smd" in imported and "reconvla_ur5.robot.arm" in imported
    assert "reconvla_ur5.policy.compact_onnx" in imported and "onnxruntime" in imported
    assert [m for m in imported if m.split(".")[0] in ("scipy", "torch")] == []
