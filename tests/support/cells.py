"""A small random compact policy with matching calibration artifacts and a loop configuration
naming them: the cell the CLI, campaign and report tests run on; a twin-server cell to record on."""

import contextlib
from pathlib import Path

import numpy as np
import torch

from reconvla_ur5.control.config import DEFAULT_CONFIG
from reconvla_ur5.policy.compact import CompactFlowConfig, CompactFlowPolicy
from reconvla_ur5.reliability.cqr import CQR
from reconvla_ur5.reliability.smd import SMD

LATENT = 32


def make_cell(root, smd_threshold=50.0, cqr_width=LATENT + 7):
    """Checkpoint, CQR (dis + a cos variant), SMD and a loop config naming them, under ``root``."""
    torch.manual_seed(0)
    policy = CompactFlowPolicy(CompactFlowConfig(image_size=32, conv_channels=(8, 16), chunk_size=4, width=LATENT,
                                                 expert_layers=1, heads=2, num_steps=3))
    policy.normalizer.action_std.fill_(0.005)
    policy.save(root / "ckpt")
    rng = np.random.default_rng(0)
    x = rng.normal(size=(600, cqr_width)).astype(np.float32)
    d = np.abs(x[:, -7:-1]).sum(axis=1) * 0.01
    CQR(max_epochs=2, hidden=(8,)).fit(x[:400], d[:400]).calibrate(x[400:], d[400:]).save(root / "cqr")
    CQR(max_epochs=2, hidden=(8,), variant="cos").fit(x[:400], d[:400] / 10).calibrate(
        x[400:], d[400:] / 10).save(root / "cqr-cos")
    home = np.array([0.45, 0.0, 0.30, np.sqrt(0.5), -np.sqrt(0.5), 0.0, 0.0, 0.0])
    smd = SMD.fit(home + rng.normal(0, [0.1, 0.1, 0.1, 0.05, 0.05, 0.05, 0.05, 0.3], size=(500, 8)))
    smd.threshold = smd_threshold
    smd.save(root / "smd")
    text = DEFAULT_CONFIG.read_text()
    for old, new in (('"../checkpoints/sim"', f'"{root / "ckpt"}"'), ('"../calibration/sim/cqr"', f'"{root / "cqr"}"'),
                     ('"../calibration/sim/smd"', f'"{root / "smd"}"')):
        assert old in text
        text = text.replace(old, new)
    (root / "sim.toml").write_text(text)
    return root


def ur5_camera(name: str, source: str | None = None, loop: bool = True) -> str:
    """A ``[cameras.NAME]`` section: 64² at 30 fps from ``source`` (default ``NAME.avi``)."""
    return (f'[cameras.{name}]\nsource = "{source or f"{name}.avi"}"\nwidth = 64\nheight = 64\nfps = 30\n'
            f'loop = {str(loop).lower()}\n')


def ur5_config(*, host: str = "127.0.0.1", servo: str = "", policy: str = 'kind = "compact"\ncheckpoint = "ckpt"\n',
               loop: str = "max_frame_age_s = 2.0\n", extra: str = "", cameras: str | None = None) -> str:
    """A ur5 cell's configuration for :func:`make_cell`'s parts beside it (``ckpt``, ``cqr``,
    ``smd``): a CB-series controller at 125 Hz, CQR selection of 3, cameras from video files
    (``scene.avi`` and ``wrist.avi``, looping, unless ``cameras`` gives the sections). The other
    arguments are TOML lines added to their sections; ``extra`` whole sections."""
    cameras = ur5_camera("scene") + ur5_camera("wrist") if cameras is None else cameras
    return (f'[robot]\nkind = "ur5"\nhost = "{host}"\n[servo]\nrate_hz = 125.0\n{servo}{extra}'
            f'[policy]\n{policy}[reliability]\nmode = "cqr"\nk = 3\ncqr = "cqr"\nsmd = "smd"\n'
            f'[loop]\n{loop}{cameras}')


def recording_cell_files(folder, *, watchdog_hz: float = 0.5) -> tuple[str, Path]:
    """``(host, config_path)``: a free 127.x address and the ur5 configuration naming it, with
    two 64² cameras from video files in ``folder`` — the cell an operator records
    demonstrations on. ``watchdog_hz``: the controller watchdog's rate (0: off); 0.5 Hz, not a
    cell's 2 Hz: on a test machine shared with other runs the servo stream can pause 0.5 s."""
    from support.twin_server import free_loopback_host
    from support.video import write_video

    for cam in ("scene", "wrist"):
        write_video(folder / f"{cam}.avi", n_frames=20, size=(64, 64), fps=30.0)
    host = free_loopback_host()
    config = Path(folder) / "cell.toml"
    config.write_text(ur5_config(host=host, servo=f"controller_watchdog_hz = {watchdog_hz}\n",
                                 extra="[teleop]\nmax_speed_m_s = 0.1\nmax_accel_m_s2 = 0.5\n"))
    return host, config


@contextlib.contextmanager
def recording_cell(folder, *, watchdog_hz: float = 0.5):
    """:func:`recording_cell_files` with ``twin-server --gripper`` running on the host:
    ``(host, config_path, server)``."""
    from support.twin_server import start_twin_server

    host, config = recording_cell_files(folder, watchdog_hz=watchdog_hz)
    with start_twin_server(host, series="cb", extra_args=("--gripper",)) as server:
        yield host, config, server
