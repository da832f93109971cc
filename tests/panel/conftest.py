"""A small, self-contained sim cell for the panel tests: a tiny untrained compact policy whose
actions drift the TCP along +x (so the arm visibly moves and, with a tight SMD threshold,
leaves the nominal states), a CQR model fitted on synthetic features, SMD statistics of
nominal TCP states around home. Built into a folder and named by a loop configuration, so
the panel drives ``reconvla-ur5 run``'s own ``run_episodes`` exactly as the CLI does."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ARTIFACTS = Path(__file__).resolve().parents[2] / "out" / "test-artifacts" / "panel"


def build_cell(folder: Path, *, drift_m: float = 0.004, step_std_m: float = 0.003, smd_threshold: float | None = None,
               k: int = 4):
    """Artifacts in ``folder`` and the sim configuration pointing at them (on_halt = wait)."""
    from scipy.spatial.transform import Rotation

    from reconvla_ur5.control.config import load_config
    from reconvla_ur5.policy.compact import CompactFlowConfig, CompactFlowPolicy, Normalizer
    from reconvla_ur5.reliability.cqr import CQR
    from reconvla_ur5.reliability.smd import SMD, smd_threshold_quantile
    from reconvla_ur5.conventions import state_from_tcp_pose

    torch.manual_seed(0)
    pcfg = CompactFlowConfig(image_size=32, conv_channels=(8, 16), chunk_size=8, width=32, expert_layers=1,
                             heads=2, num_steps=3)
    norm = Normalizer(torch.zeros(8), torch.ones(8),
                      torch.tensor([drift_m, 0, 0, 0, 0, 0, 0.0]),
                      torch.tensor([step_std_m] * 3 + [step_std_m * 5 / 3] * 3 + [0.1]))
    policy = CompactFlowPolicy(pcfg, norm)
    policy.save(folder / "policy")
    rng = np.random.default_rng(0)
    width = policy.latent_dim + 7
    x = rng.normal(size=(600, width)).astype(np.float32)
    d = np.abs(x[:, -7:-1]).sum(axis=1) * 0.01 + rng.exponential(0.01, size=600)
    CQR(max_epochs=3, hidden=(16,), seed=0).fit(x[:400], d[:400]).calibrate(x[400:], d[400:]).save(folder / "cqr")
    from reconvla_ur5.envs.task_env import TaskEnv

    env = TaskEnv(load_config())
    env.reset("wipes_near_red_cup", "standard", seed=0, render=False)
    home = Rotation.from_rotvec(env.arm.read().tcp_pose_base[3:])
    env.close()

    def states(n):
        pos = rng.normal([0.45, 0.0, 0.28], [0.05, 0.08, 0.05], size=(n, 3))
        yaw = Rotation.from_euler("z", rng.uniform(-0.6, 0.6, size=(n, 1)))
        rot = (Rotation.from_rotvec(rng.normal(0.0, 0.05, size=(n, 3))) * yaw * home).as_rotvec()
        return np.stack([state_from_tcp_pose(np.concatenate([p, r]), g)
                         for p, r, g in zip(pos, rot, rng.uniform(0, 1, size=n))])

    smd = SMD.fit(states(2000), ridge=1e-6)
    smd.threshold = smd_threshold_quantile(smd.score(states(500)), 0.99)
    smd.save(folder / "smd")
    cfg = load_config()
    cfg = dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, checkpoint=folder / "policy"))
    cfg = cfg.replace("reliability", cqr=folder / "cqr", smd=folder / "smd", k=k, mode="cqr",
                      smd_threshold=smd_threshold)
    return cfg.replace("loop", on_halt="wait", halt_timeout_s=0.0)


@pytest.fixture(scope="session")
def cell(tmp_path_factory):
    """The panel tests' sim cell (see the module docstring)."""
    return build_cell(tmp_path_factory.mktemp("cell"))


@pytest.fixture(scope="session")
def still_cell(tmp_path_factory):
    """The same cell with a policy that does not drift: the arm wanders a few mm around home
    for as long as a test needs (no SMD gate, no hold limit)."""
    cfg = build_cell(tmp_path_factory.mktemp("still"), drift_m=0.0, step_std_m=0.0003)
    return cfg.replace("reliability", smd_gate=False).replace("loop", max_hold_steps=10_000)


@pytest.fixture(scope="module")
def browser():
    """One headless Debian chromium for the module (Playwright)."""
    import tempfile

    from playwright.sync_api import sync_playwright
    from support.browser import launch_chromium

    with tempfile.TemporaryDirectory() as profile, sync_playwright() as pw:
        try:
            ctx = launch_chromium(pw, profile, viewport={"width": 1280, "height": 860})
        except FileNotFoundError as missing:
            pytest.fail(str(missing))
        ctx.set_default_timeout(60_000)  # no Playwright call may wait for ever on a starved renderer
        yield ctx
        ctx.close()


@pytest.fixture
def artifacts(request, tmp_path):
    """Where a test keeps its screenshots: ``tmp_path`` and ``out/test-artifacts/panel``."""
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    print(f"\n[panel artifacts] {tmp_path} and {ARTIFACTS}", file=sys.stderr)
    return [tmp_path, ARTIFACTS]
