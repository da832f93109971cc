"""From a :class:`~reconvla_ur5.control.config.LoopConfig` to the parts the loop runs on.

This is the one place where configuration picks implementations (robot backend, policy,
cameras, artifacts); the loop itself has no such branches.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from reconvla_ur5.camera.opencv import OpenCVCamera
from reconvla_ur5.control.config import LoopConfig
from reconvla_ur5.control.loop import ControlLoop, Reliability
from reconvla_ur5.control.operator import OperatorChannel
from reconvla_ur5.robot.arm import Arm

FIRST_FRAME_TIMEOUT_S = 5.0
CALIBRATE_HINT = "produce it with `reconvla-ur5 calibrate` (docs/calibration-guide.md)"


class MissingArtifact(ValueError):
    """A calibration artifact or checkpoint the configuration names is not there."""


def _require(folder: Path | None, files: tuple[str, ...], what: str, key: str, source: str, hint: str) -> Path:
    if folder is None:
        raise MissingArtifact(f"{source}: {key} is not set; it must name the {what} folder")
    for name in files:
        if not (folder / name).is_file():
            raise MissingArtifact(f"{folder / name}: missing ({what}, {key} in {source}); {hint}")
    return folder


def load_reliability(cfg: LoopConfig):
    """``(cqr, smd, threshold)``. CQR is required in ``cqr`` mode and loaded in any mode
    when present (so every mode records the bounds); SMD is required when the gate is on."""
    from reconvla_ur5.reliability.cqr import CQR
    from reconvla_ur5.reliability.smd import SMD

    r = cfg.reliability
    cqr_files, smd_files = ("cqr.json", "cqr.safetensors"), ("smd.json", "smd.safetensors")
    cqr = smd = None
    if r.mode == "cqr" or (r.cqr is not None and all((r.cqr / f).is_file() for f in cqr_files)):
        cqr = CQR.load(_require(r.cqr, cqr_files, "CQR model", "[reliability] cqr", cfg.source, CALIBRATE_HINT))
    if r.smd_gate or (r.smd is not None and all((r.smd / f).is_file() for f in smd_files)):
        smd = SMD.load(_require(r.smd, smd_files, "SMD statistics", "[reliability] smd", cfg.source, CALIBRATE_HINT))
    threshold = r.smd_threshold if r.smd_threshold is not None else (smd.threshold if smd is not None else None)
    if r.smd_gate and threshold is None:
        raise MissingArtifact(f"{r.smd / 'smd.json'}: field 'threshold' is null and [reliability] smd_threshold "
                              f"is unset in {cfg.source}; the SMD gate needs a threshold")
    return cqr, smd, threshold


def load_policy(cfg: LoopConfig):
    """The configured policy: from its checkpoint folder, or connected to its server. A torch
    policy leaves torch on one thread: tiny models on shared CPUs contend (docs/conventions.md);
    the ONNX policy and the remote client import no torch."""
    policy = _load_policy(cfg)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)
    return policy


def _load_policy(cfg: LoopConfig):
    p = cfg.policy
    if p.kind == "remote":
        from reconvla_ur5.policy.remote.client import RemotePolicy, check_compatible

        try:
            policy = RemotePolicy(p.host, p.port, token=p.token, timeout_s=p.timeout_s,
                                  connect_timeout_s=p.connect_timeout_s, latent_steps=p.latent_steps)
        except RuntimeError as err:  # unreachable: a clear line, like a missing checkpoint
            raise ConnectionError(f"{cfg.source}: [policy] {err}") from None
        try:
            check_compatible(policy.metadata, cameras=cfg.loop.cameras, expect_sha256=p.sha256,
                             source=f"{cfg.source}: [policy] {policy.uri}")
        except ValueError:
            policy.close()
            raise
        return policy
    if p.kind == "compact":
        from reconvla_ur5.policy.checkpoint import load_compact
        from reconvla_ur5.policy.compact_config import CONFIG_FILE, WEIGHTS_FILE

        folder = _require(p.checkpoint, (CONFIG_FILE, WEIGHTS_FILE), "compact policy checkpoint",
                          "[policy] checkpoint", cfg.source, "train it with `reconvla-ur5 train-policy`")
        policy = load_compact(folder)
        policy.warm_up(cfg.reliability.k)
        return policy
    from reconvla_ur5.policy.pi0 import Pi0Adapter

    if p.checkpoint is None or not p.checkpoint.is_dir():
        raise MissingArtifact(f"{cfg.source}: [policy] checkpoint {p.checkpoint}: no π0 checkpoint folder "
                              f"(see docs/pi0-adapter.md)")
    return Pi0Adapter.from_checkpoint(p.checkpoint)


def open_ur5(cfg: LoopConfig):
    """A real controller and its OpenCV cameras: ``(backend, cameras)``; cameras started."""
    from reconvla_ur5.robot.ur_rtde_backend import URRTDEBackend

    missing = sorted(set(cfg.loop.cameras) - set(cfg.cameras))
    if missing:
        raise ValueError(f"{cfg.source}: [cameras.{missing[0]}] missing; the ur5 backend needs a source "
                         f"for every camera in [loop] cameras")
    backend = URRTDEBackend(cfg.robot.host, cfg.robot.rtde_frequency_hz, rt_priority=cfg.robot.rtde_rt_priority)
    cameras = {}
    try:
        for name in cfg.loop.cameras:
            c = cfg.cameras[name]
            cameras[name] = OpenCVCamera(name, c.source, c.width, c.height, c.fps, loop=c.loop)
            cameras[name].start()
        deadline = time.monotonic() + FIRST_FRAME_TIMEOUT_S
        while any(cam.latest() is None for cam in cameras.values()):
            if time.monotonic() > deadline:
                silent = sorted(n for n, cam in cameras.items() if cam.latest() is None)
                raise ConnectionError(f"cameras {silent}: no frame within {FIRST_FRAME_TIMEOUT_S} s")
            time.sleep(0.01)
    except BaseException:
        for cam in cameras.values():
            cam.stop()
        backend.disconnect()
        raise
    return backend, cameras


def check_parts(cfg: LoopConfig, policy, cqr, smd) -> None:
    """The loaded parts fit each other: the CQR model's feature width is the policy's latent
    width plus the action's, the SMD statistics are of the loop's state, the loop captures every
    camera the policy reads."""
    from reconvla_ur5.conventions import ACTION_DIM, STATE_DIM

    missing = sorted(set(policy.cameras) - set(cfg.loop.cameras))
    if missing:  # otherwise every decision fails on the missing image
        raise ValueError(f"{cfg.source}: [loop] cameras: expected every camera the policy reads "
                         f"{list(policy.cameras)}, got {list(cfg.loop.cameras)} (no {missing})")
    latent = int(policy.latent_dim)
    if cqr is not None and cqr.feature_width != latent + ACTION_DIM:
        raise ValueError(f"{cfg.reliability.cqr / 'cqr.json'}: feature width {cqr.feature_width} does not match the "
                         f"policy's latent width {latent} + {ACTION_DIM} = {latent + ACTION_DIM}; recalibrate with "
                         f"`reconvla-ur5 calibrate cqr`")
    if smd is not None and smd.width != STATE_DIM:
        raise ValueError(f"{cfg.reliability.smd / 'smd.json'}: width {smd.width}; the loop's state is "
                         f"{STATE_DIM}-D [x, y, z, qx, qy, qz, qw, grip]")


def judged_by_operator(cfg: LoopConfig) -> bool:
    """Whether an episode's success is the operator's to judge (a real cell) rather than the
    task's predicate on the twin's poses."""
    return cfg.robot.kind != "twin"


def open_cell(cfg: LoopConfig):
    """Where the configured robot's episodes run: the twin's scenes or a real arm."""
    from reconvla_ur5.control.episode import TwinCell, UR5Cell

    return UR5Cell(cfg) if judged_by_operator(cfg) else TwinCell(cfg)


def make_loop(cfg: LoopConfig, arm: Arm, cameras: dict, policy, cqr, smd, threshold,
              operator: OperatorChannel | None = None) -> ControlLoop:
    """The loop on ``arm`` with the configured mode, K and gate, and the artifacts
    :func:`load_reliability` returned."""
    r = cfg.reliability
    reliability = Reliability(mode=r.mode, k=r.k, cqr=cqr, smd=smd, smd_threshold=threshold, gate_enabled=r.smd_gate)
    return ControlLoop(arm, cameras, policy, reliability, timing=cfg.loop, operator=operator)
