"""Fuzzing the command line (``reconvla_ur5.cli.main``): ``run``, ``campaign``, ``report`` and
``calibrate`` with random subsets of their flags, each with a random value (wrong type,
non-finite, out of range, a missing / wrong-kind path, or valid).

Nothing here runs an episode, a campaign or a fit: the functions that would do the work are
replaced by a stand-in that first checks what it was handed (the loop configuration must
pass :func:`fuzz.common.assert_safe_config`) and then stops the command. The property: exit
0 or 2 (argparse's own usage errors and ``--help`` included), on 2 a last stderr line from
the command naming what is wrong, never a traceback — and no file that existed before
changed (the ``--out`` folders, the shipped artifacts).
"""

from __future__ import annotations

import shutil

import pytest
from fuzz.common import REPO_ROOT, assert_safe_config, examples, snapshot
from hypothesis import given, settings
from hypothesis import strategies as st

from reconvla_ur5 import cli


class WouldRun(Exception):
    """The command got past its checks to the work itself."""


NUMBERS = st.one_of(st.sampled_from(("0", "-1", "1", "2", "10", "64", "65", "1000", "2147483648", "1e9", "nan", "inf",
                                     "-inf", "0.5", "1,2", "", "x", "0x10", "１")),
                    st.integers(-(10**12), 10**12).map(str))
FLOATS = st.one_of(NUMBERS, st.floats(allow_nan=True, allow_infinity=True).map(repr))
TEXT = st.one_of(st.sampled_from(("", "-", "--", "wipes_near_red_cup", "standard", "cqr", "twin", "ur5", "enforce",
                                  "wait", "abort", "127.0.0.1", "0.0.0.0", "::1", "localhost", "10.0.0.1",
                                  "secret-token", "short", "all", "dis", "piw", "quantile", "youden", "a,b")),
                 st.text(max_size=12).filter(lambda s: "\x00" not in s))


@pytest.fixture(scope="module")
def pool(tmp_path_factory):
    """Paths the flags may name: existing folders holding a file, an existing file, missing
    paths, a broken config, a copy of the sim cell's config (absolute paths)."""
    root = tmp_path_factory.mktemp("cli")
    (root / "out").mkdir()
    (root / "out" / "keep.txt").write_text("existing output\n")
    (root / "file.txt").write_text("a file, not a folder\n")
    (root / "empty").mkdir()
    (root / "bad.toml").write_text("[loop\ndecision_dt_s = ")
    (root / "campaign").mkdir()
    (root / "campaign" / "campaign.json").write_text("{not json")
    sim = (REPO_ROOT / "configs" / "sim.toml").read_text().replace('"../', f'"{REPO_ROOT}/')
    (root / "sim.toml").write_text(sim)
    shutil.copy(REPO_ROOT / "campaigns" / "action_selection.toml", root / "spec.toml")
    (root / "spec.toml").write_text((root / "spec.toml").read_text().replace('"../', f'"{REPO_ROOT}/'))
    return root


def paths(pool, *extra):
    names = ["out", "out/keep.txt", "file.txt", "empty", "missing", "missing/deeper", "bad.toml", "campaign",
             "sim.toml", "spec.toml", "n" * 300, "out/" + "n" * 300, *extra]
    return st.sampled_from([str(pool / n) for n in names])


def flags_of(pool, command: str):
    """(flag, value strategy or None for a switch) per flag of ``command``."""
    p = paths(pool)
    if command == "run":
        return {"--config": p, "--task": TEXT, "--condition": TEXT, "--mode": TEXT, "--k": NUMBERS,
                "--episodes": NUMBERS, "--seed": NUMBERS, "--robot": TEXT, "--host": TEXT, "--safety": TEXT,
                "--no-smd-gate": None, "--on-halt": TEXT, "--max-steps": NUMBERS, "--out": p, "--quiet": None,
                "--panel": None, "--panel-host": TEXT, "--panel-port": NUMBERS, "--panel-token": TEXT,
                "--panel-autostart": None, "--label-trials": None, "--panel-exit": None}
    if command == "campaign":
        return {"--spec": p, "--all": None, "--out": p, "--claims": p, "--results": p, "--doc": p, "--resume": None,
                "--workers": NUMBERS, "--backend": st.sampled_from(("local", "ray", "x")), "--address": TEXT,
                "--trials-per-cell": NUMBERS, "--quiet": None, "--panel": None, "--panel-host": TEXT,
                "--panel-port": NUMBERS, "--panel-token": TEXT}
    if command == "report":
        return {"": p, "--all": None, "--out": p, "--tables": TEXT, "--holdout": p, "--claims": p, "--results": p,
                "--doc": p}
    if command == "calibrate cqr":
        return {"--dataset": p, "--policy": st.one_of(p, st.just(str(REPO_ROOT / "checkpoints" / "sim"))),
                "--out": p, "--seeds": NUMBERS, "--alpha": FLOATS, "--tau": FLOATS, "--variant": TEXT,
                "--split": st.sampled_from(("0.6,0.2,0.2", "1,0,0", "nan,0.5,0.5", "0.5,0.5", "a,b,c")),
                "--seed": NUMBERS, "--stride": NUMBERS, "--max-episodes": NUMBERS, "--hidden": NUMBERS,
                "--epochs": NUMBERS, "--val-fraction": FLOATS, "--closed-loop": None, "--tasks": TEXT,
                "--condition": TEXT, "--episodes": NUMBERS, "--layout-seed": NUMBERS, "--max-steps": NUMBERS,
                "--quiet": None, "--force": None}
    assert command == "calibrate smd"
    return {"--dataset": p, "--out": p, "--method": TEXT, "--gamma": FLOATS, "--unit": TEXT, "--holdout": FLOATS,
            "--calibration-dataset": p, "--campaign": p, "--campaign-distances": TEXT, "--youden-alpha": FLOATS,
            "--taus": st.one_of(FLOATS, st.sampled_from(("0.5:1.0:0.005", "0:1:0", "1:0:0.1", "0:1:1e-12", "0:inf:1",
                                                         "nan:1:0.1", "a:b:c", "0.9,0.95"))),
            "--ridge": FLOATS, "--seed": NUMBERS}


@st.composite
def argv_for(draw, pool, command: str):
    flags = flags_of(pool, command)
    chosen = draw(st.lists(st.sampled_from(sorted(flags)), max_size=8, unique=True))
    argv = command.split()
    for flag in chosen:
        strategy = flags[flag]
        if flag:
            argv.append(flag)
        if strategy is not None:
            argv.append(draw(strategy))
    if draw(st.integers(0, 9)) == 0:
        argv.insert(draw(st.integers(1, len(argv))), draw(st.sampled_from(("--help", "--bogus", "-", "--k=1"))))
    return argv


@pytest.fixture
def stand_ins(monkeypatch):
    """Replace the work of each command by a check of what it was handed."""
    from reconvla_ur5.control.operator import OperatorChannel
    from reconvla_ur5.jobs import calibrate, campaign, report, run, with_panel

    def run_episodes(cfg, **kwargs):
        assert_safe_config(cfg)
        raise WouldRun("run_episodes")

    def serve(args, cfg_or_spec, *rest, **kwargs):
        if hasattr(cfg_or_spec, "loop"):
            assert_safe_config(cfg_or_spec)
        raise WouldRun("panel")

    def stop(*args, **kwargs):
        raise WouldRun("work")

    monkeypatch.setattr(run, "run_episodes", run_episodes)
    monkeypatch.setattr(run, "operator_for", lambda cfg: OperatorChannel())  # no stdin reader
    monkeypatch.setattr(with_panel, "serve_run", serve)
    monkeypatch.setattr(with_panel, "serve_campaign", serve)
    monkeypatch.setattr(campaign, "run_campaign", stop)
    monkeypatch.setattr(campaign, "run_suite", stop)
    monkeypatch.setattr(report, "report_suite", stop)
    monkeypatch.setattr(calibrate, "_collect_open_loop", stop)
    monkeypatch.setattr(calibrate, "_collect_closed_loop", stop)
    monkeypatch.setattr(calibrate.smd_cal, "read_campaigns", stop)


def _check(argv, capsys, prog: str) -> None:
    try:
        rc = cli.main(argv)
    except WouldRun:
        return
    except SystemExit as exit_:  # argparse: --help (0) or a usage error (2)
        rc = exit_.code
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err
    assert rc in (0, 2), f"exit {rc}: {err[-500:]}"
    if rc == 2:
        last = err.strip().splitlines()[-1] if err.strip() else ""
        assert last.startswith(f"reconvla-ur5 {prog}"), f"last stderr line {last!r}"


SHIPPED = [REPO_ROOT / "calibration" / "sim" / "cqr", REPO_ROOT / "calibration" / "sim" / "smd",
           REPO_ROOT / "checkpoints" / "sim", REPO_ROOT / "configs", REPO_ROOT / "docs" / "results"]


@pytest.mark.parametrize("command, ci", [("run", 40), ("campaign", 30), ("report", 25), ("calibrate cqr", 20),
                                         ("calibrate smd", 25)])
def test_random_flags(pool, stand_ins, capsys, monkeypatch, command, ci):
    monkeypatch.chdir(pool)  # relative defaults (out/run, calibration/sim/cqr) land in the pool
    before = {str(f): snapshot(f) for f in (pool, *SHIPPED)}

    @settings(max_examples=examples(ci))
    @given(argv=argv_for(pool, command))
    def fuzz(argv):
        _check(argv, capsys, command.split()[0])
        assert (pool / "out" / "keep.txt").read_text() == "existing output\n"

    fuzz()
    after = {str(f): snapshot(f) for f in (pool, *SHIPPED)}
    for folder, files in before.items():  # new files may appear in the pool (a fresh --out), none may change
        changed = [name for name, digest in files.items() if after[folder].get(name) != digest]
        assert not changed, f"{folder}: changed {changed}"


@pytest.mark.parametrize("argv", [["run", "--help"], ["campaign", "--help"], ["report", "--help"],
                                  ["calibrate", "cqr", "--help"], ["calibrate", "smd", "--help"], ["--help"], []])
def test_help(capsys, argv):
    try:
        rc = cli.main(argv)
    except SystemExit as exit_:
        rc = exit_.code
    out, _ = capsys.readouterr()
    assert rc == (2 if not argv else 0) and "usage" in out.lower()


@pytest.mark.parametrize("argv", [
    ["run", "--config", "/nonexistent.toml", "--out", "/tmp/" + "n" * 300 + "/x"],
    ["report", "/tmp/" + "n" * 300],
    ["calibrate", "smd", "--dataset", "/tmp/" + "n" * 300, "--out", "/tmp/" + "m" * 300],
    ["calibrate", "cqr", "--dataset", "/tmp/x", "--policy", "/tmp/" + "n" * 300, "--out", "/tmp/" + "m" * 300],
])
def test_a_name_too_long(stand_ins, capsys, argv):
    """Before: OSError "File name too long" (from Path.exists / is_dir) escaped the commands as a
    traceback. After: exit 2 with one line."""
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"reconvla-ur5 {argv[0]}") and "File name too long" in err[0]


@pytest.mark.parametrize("taus", ["0:1:1e-12", "0:inf:1"])
def test_taus_grid_of_too_many_levels(stand_ins, capsys, taus):
    """Before (found by the long profile): ``calibrate smd --taus 0:1:1e-12`` asked numpy for
    8 TB (MemoryError, a traceback; 1e-9 would have taken 8 GB). After: argparse's usage error."""
    with pytest.raises(SystemExit) as exit_:
        cli.main(["calibrate", "smd", "--dataset", "x", "--taus", taus])
    assert exit_.value.code == 2
    assert "at most 100000 levels" in capsys.readouterr().err.strip().splitlines()[-1]
