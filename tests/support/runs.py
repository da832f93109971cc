"""``reconvla-ur5 run`` in a subprocess for the fault tests: start it, wait for its steps, read
its exit, its one line on stderr and its episode record.

::

    from support.runs import exit_code, recorded, run_process, stderr_line, wait_for_steps

    with run_process(cell, host, out, max_steps=400) as proc:   # cell / "ur5.toml"
        wait_for_steps(proc, out, 3)
        ...inject a fault...
        assert exit_code(proc) == 3
    episode, entry = recorded(out)
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
EXIT_S = 10.0  # from the fault or signal to the process's exit (measured: about 3 s)


@contextlib.contextmanager
def run_process(cell, host, out, max_steps, config="ur5.toml", env=None, extra_args=()):
    """``reconvla-ur5 run`` on ``host`` in a subprocess (stdin empty, stdout / stderr to files
    beside ``out``), with ``extra_args`` after its own; killed on leaving if still running."""
    cmd = [sys.executable, "-m", "reconvla_ur5.cli", "run", "--config", str(cell / config), "--host", host,
           "--max-steps", str(max_steps), "--out", str(out), "--quiet", *extra_args]
    with open(out.with_suffix(".stdout"), "w") as stdout, open(out.with_suffix(".stderr"), "w") as stderr:
        proc = subprocess.Popen(cmd, cwd=REPO, stdin=subprocess.DEVNULL, stdout=stdout, stderr=stderr, env=env)
        try:
            yield proc
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def stderr_line(out) -> str:
    """Our one line on stderr (ur_rtde's own chatter on a lost connection aside); no traceback."""
    text = out.with_suffix(".stderr").read_text()
    ours = [line for line in text.splitlines() if line.startswith("reconvla-ur5")]
    assert "Traceback" not in text and len(ours) == 1, text
    return ours[0]


def steps_recorded(out) -> list[dict]:
    """The running (or last) episode's ``steps.jsonl`` so far, parsed."""
    files = list(out.glob("episodes/*/steps.jsonl"))
    if not files:
        return []
    lines = files[0].read_text().splitlines()
    return [json.loads(line) for line in lines if line.endswith("}")]  # a line being written is left out


def wait_for_steps(proc, out, n, timeout_s=60.0) -> None:
    """Until the running episode has recorded ``n`` steps."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, out.with_suffix(".stderr").read_text()
        files = list(out.glob("episodes/*/steps.jsonl"))
        if files and len(files[0].read_text().splitlines()) >= n:
            return
        time.sleep(0.05)
    raise AssertionError(f"fewer than {n} steps within {timeout_s} s")


def exit_code(proc, within_s: float = EXIT_S) -> int:
    """The process's exit code, which must come within ``within_s``."""
    try:
        return proc.wait(timeout=within_s)
    except subprocess.TimeoutExpired:
        raise AssertionError(f"still running after {within_s} s") from None


def recorded(out) -> tuple[dict, dict]:
    """``(episode.json, the summary's entry)`` of the run's one episode."""
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["episodes"]) == 1
    ep = summary["episodes"][0]
    return json.loads((Path(ep["episode_dir"]) / "episode.json").read_text()), ep
