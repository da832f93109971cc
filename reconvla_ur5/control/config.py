"""The loop's configuration: one TOML file chooses the robot, the policy and the mode.

Sections (every key optional; defaults are the dataclasses below)::

    [robot]        kind = "twin" | "ur5", host, rtde_frequency_hz, rtde_rt_priority
    [servo]        rate_hz (125 CB / 500 e-series), lookahead_s, gain, ... (robot.arm.ServoConfig)
    [kinematics]   base_frame, tool_frame, tcp_offset (x, y, z, rx, ry, rz in the tool frame;
                   robot.kinematics.KinematicsConfig)
    [safety]       mode = "enforce" | "observe", clamps and zone thresholds (robot.safety.SafetyConfig)
    [policy]       kind = "compact" | "pi0", checkpoint (folder); or kind = "remote", host, port,
                   token, timeout_s, connect_timeout_s, latent_steps, sha256 (docs/remote-policy.md)
    [reliability]  mode = "default" | "random" | "mean" | "cqr", k, cqr (folder), smd (folder),
                   smd_gate, smd_threshold (overrides the artifact's)
    [loop]         decision_dt_s, actions_per_decision, max_frame_age_s, decision_timeout_s,
                   max_hold_steps, on_halt = "abort" | "wait", halt_timeout_s, cameras
    [cameras.NAME] source (device index or path), width, height, fps, loop — real cameras only;
                   on the twin the cameras are its renderers, named by ``[loop] cameras``.

Relative paths are resolved against the folder of the file that names them. Bad input gets
a one-line ``ValueError`` naming the file, section and key.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

from reconvla_ur5.conventions import CAMERAS
from reconvla_ur5.files import REPO_ROOT, read_toml
from reconvla_ur5.reliability.selection import MODES as SELECTION_MODES
from reconvla_ur5.robot.arm import ServoConfig
from reconvla_ur5.robot.kinematics import KinematicsConfig
from reconvla_ur5.robot.safety import Envelope, SafetyConfig

ROBOT_KINDS = ("twin", "ur5")
POLICY_KINDS = ("compact", "pi0", "remote")
ON_HALT = ("abort", "wait")
DEFAULT_CONFIG = REPO_ROOT / "configs" / "sim.toml"


@dataclass(frozen=True)
class RobotConfig:
    """``kind`` picks the backend; ``host`` is the controller's address and
    ``rtde_frequency_hz`` its RTDE rate (``ur5``; −1: ur_rtde's choice); ``rtde_rt_priority``
    the real-time priority ur_rtde gives the thread that connects (−1: none; see
    :class:`~reconvla_ur5.robot.ur_rtde_backend.URRTDEBackend` for why). The twin runs on its
    simulated clock (``waitPeriod`` advances physics), so episodes are deterministic."""

    kind: str = "twin"
    host: str = ""
    rtde_frequency_hz: float = -1.0
    rtde_rt_priority: int = -1


@dataclass(frozen=True)
class PolicyConfig:
    """``compact`` / ``pi0``: a checkpoint folder loaded in this process. ``remote``: a policy
    served by ``reconvla-ur5 serve-policy`` on ``host:port`` (``token`` when it binds beyond
    loopback); a decision later than ``timeout_s`` holds the arm, ``connect_timeout_s``
    bounds the first connection; ``latent_steps`` latents per chunk travel (the loop scores
    the first); ``sha256``, when set, is the checkpoint the server must serve."""

    kind: str = "compact"
    checkpoint: Path | None = None
    host: str = "127.0.0.1"
    port: int = 8765
    token: str | None = None
    timeout_s: float = 2.0
    connect_timeout_s: float = 10.0
    latent_steps: int = 1
    sha256: str | None = None


@dataclass(frozen=True)
class ReliabilityConfig:
    """Selection mode over ``k`` candidates, the artifact folders and the SMD gate."""

    mode: str = "cqr"
    k: int = 10
    cqr: Path | None = None
    smd: Path | None = None
    smd_gate: bool = True
    smd_threshold: float | None = None


@dataclass(frozen=True)
class LoopTiming:
    """``decision_dt_s``: time per executed action (10 Hz in the sim cell);
    ``actions_per_decision``: how many actions of a chunk run before re-deciding (paper: 1);
    ``max_frame_age_s``: older frames hold the arm; ``decision_timeout_s``: the watchdog's
    limit on one decision's wall time; ``max_hold_steps``: consecutive holds (stale frames,
    no valid candidate, refused targets) after which the episode ends; ``on_halt``: what an
    SMD halt waits for — ``abort`` ends the episode at once, ``wait`` waits
    ``halt_timeout_s`` (0: forever) for the operator."""

    decision_dt_s: float = 0.1
    actions_per_decision: int = 1
    max_frame_age_s: float = 0.25
    decision_timeout_s: float = 5.0
    max_hold_steps: int = 50
    on_halt: str = "abort"
    halt_timeout_s: float = 0.0
    cameras: tuple[str, ...] = CAMERAS


@dataclass(frozen=True)
class CameraConfig:
    """An OpenCV source (device index, device path or video file), the resolution frames are
    delivered at, the rate, and whether a file restarts at its end."""

    source: int | str = 0
    width: int = 128
    height: int = 128
    fps: float = 30.0
    loop: bool = False


@dataclass(frozen=True)
class LoopConfig:
    """Everything that differs between cells and runs; the loop has no other switches."""

    robot: RobotConfig = field(default_factory=RobotConfig)
    servo: ServoConfig = field(default_factory=ServoConfig)
    kinematics: KinematicsConfig = field(default_factory=KinematicsConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    reliability: ReliabilityConfig = field(default_factory=ReliabilityConfig)
    loop: LoopTiming = field(default_factory=LoopTiming)
    cameras: dict[str, CameraConfig] = field(default_factory=dict)
    source: str = "<defaults>"

    def replace(self, section: str, **changes) -> LoopConfig:
        """A copy with keys of one section changed (CLI overrides); validated like the file."""
        current = getattr(self, section)
        try:
            updated = dataclasses.replace(current, **changes)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{self.source}: [{section}] {err}") from None
        cfg = dataclasses.replace(self, **{section: updated})
        cfg.validate()
        return cfg

    def validate(self) -> None:
        where = self.source
        if self.robot.kind not in ROBOT_KINDS:
            raise ValueError(f"{where}: [robot] kind: expected one of {ROBOT_KINDS}, got {self.robot.kind!r}")
        if self.robot.kind == "ur5" and not self.robot.host:
            raise ValueError(f"{where}: [robot] host: the ur5 backend needs the controller's IP address")
        if self.policy.kind not in POLICY_KINDS:
            raise ValueError(f"{where}: [policy] kind: expected one of {POLICY_KINDS}, got {self.policy.kind!r}")
        p = self.policy
        if p.kind == "remote":
            if not (isinstance(p.port, int) and not isinstance(p.port, bool) and 0 < p.port < 65536):
                raise ValueError(f"{where}: [policy] port: expected 1..65535, got {p.port!r}")
            for name in ("timeout_s", "connect_timeout_s"):
                value = getattr(p, name)
                if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                    raise ValueError(f"{where}: [policy] {name}: expected a positive number of seconds, got {value!r}")
            if not p.timeout_s < self.loop.decision_timeout_s:
                raise ValueError(f"{where}: [policy] timeout_s ({p.timeout_s} s) must be below [loop] decision_timeout_s "
                                 f"({self.loop.decision_timeout_s} s), or the watchdog halts before a late reply holds")
            if not (isinstance(p.latent_steps, int) and not isinstance(p.latent_steps, bool) and p.latent_steps >= 1):
                raise ValueError(f"{where}: [policy] latent_steps: expected a positive integer, got {p.latent_steps!r}")
        r = self.reliability
        if r.mode not in SELECTION_MODES:
            raise ValueError(f"{where}: [reliability] mode: expected one of {SELECTION_MODES}, got {r.mode!r}")
        if not (isinstance(r.k, int) and r.k >= 1):
            raise ValueError(f"{where}: [reliability] k: expected a positive integer, got {r.k!r}")
        if r.smd_threshold is not None and not (math.isfinite(r.smd_threshold) and r.smd_threshold > 0):
            raise ValueError(f"{where}: [reliability] smd_threshold: expected a positive number, got {r.smd_threshold!r}")
        t = self.loop
        if t.on_halt not in ON_HALT:
            raise ValueError(f"{where}: [loop] on_halt: expected one of {ON_HALT}, got {t.on_halt!r}")
        for name in ("decision_dt_s", "max_frame_age_s", "decision_timeout_s"):
            if not getattr(t, name) > 0:
                raise ValueError(f"{where}: [loop] {name}: expected a positive number of seconds, got {getattr(t, name)!r}")
        if not (isinstance(t.max_hold_steps, int) and t.max_hold_steps >= 1):
            raise ValueError(f"{where}: [loop] max_hold_steps: expected a positive integer, got {t.max_hold_steps!r}")
        if not (isinstance(t.actions_per_decision, int) and t.actions_per_decision >= 1):
            raise ValueError(f"{where}: [loop] actions_per_decision: expected a positive integer, "
                             f"got {t.actions_per_decision!r}")
        if len(self.kinematics.tcp_offset) != 6:
            raise ValueError(f"{where}: [kinematics] tcp_offset: expected 6 numbers [x, y, z, rx, ry, rz]")


_PATH_KEYS = {("policy", "checkpoint"), ("reliability", "cqr"), ("reliability", "smd")}


def _build(cls, values: dict, where: str, section: str, base_dir: Path):
    if not isinstance(values, dict):
        raise ValueError(f"{where}: [{section}] must be a table")
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ValueError(f"{where}: [{section}] unknown key(s) {unknown}; expected some of {sorted(known)}")
    kwargs = {}
    for key, value in values.items():
        if (section, key) in _PATH_KEYS and value is not None:
            value = (base_dir / value).resolve()
        elif isinstance(value, list):
            value = tuple(value)
        if section == "safety" and key == "envelope":
            value = _build(Envelope, value, where, "safety.envelope", base_dir)
        kwargs[key] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{where}: [{section}] {err}") from None


_SECTIONS = {"robot": RobotConfig, "servo": ServoConfig, "kinematics": KinematicsConfig,
             "safety": SafetyConfig, "policy": PolicyConfig, "reliability": ReliabilityConfig,
             "loop": LoopTiming}


def load_config(path: str | Path = DEFAULT_CONFIG) -> LoopConfig:
    """Read and validate a loop configuration file (see the module docstring)."""
    path = Path(path)
    data = read_toml(path, "configuration file")
    unknown = sorted(set(data) - set(_SECTIONS) - {"cameras"})
    if unknown:
        raise ValueError(f"{path}: unknown section(s) {unknown}; expected some of {sorted(_SECTIONS) + ['cameras']}")
    base_dir = path.resolve().parent
    kwargs = {name: _build(cls, data.get(name, {}), str(path), name, base_dir) for name, cls in _SECTIONS.items()}
    cameras = {}
    for name, values in data.get("cameras", {}).items():
        if isinstance(values, dict) and isinstance(values.get("source"), str) and not values["source"].startswith("/dev/"):
            values = {**values, "source": str((base_dir / values["source"]).resolve())}
        cameras[name] = _build(CameraConfig, values, str(path), f"cameras.{name}", base_dir)
    cfg = LoopConfig(**kwargs, cameras=cameras, source=str(path))
    cfg.validate()
    return cfg
