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
    [teleop]       max_speed_m_s, max_angular_rad_s, accelerations, release_timeout_s, deadzone:
                   an operator driving the arm (record-demos --robot ur5; teleop.config.TeleopConfig)
    [cameras.NAME] source (device index, or path: video file, device, named pipe), width, height, fps,
                   loop — real cameras only;
                   on the twin the cameras are its renderers, named by ``[loop] cameras``.

Relative paths are resolved against the folder of the file that names them. Bad input gets
a one-line ``ValueError`` naming the file, section and key. Numbers must be finite; beyond
their types, the physical bounds are: ``[reliability] k`` ≤ :data:`MAX_K`; the workspace box
and ``[safety.envelope] max_radius_m`` within :data:`MAX_REACH_M` of the base; ``max_step_m``
≤ :data:`MAX_TCP_SPEED_M_S` × ``decision_dt_s``; ``max_step_rad`` ≤ π; at least one camera.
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
from reconvla_ur5.teleop.config import TeleopConfig

ROBOT_KINDS = ("twin", "ur5")
POLICY_KINDS = ("compact", "pi0", "remote")
ON_HALT = ("abort", "wait")
DEFAULT_CONFIG = REPO_ROOT / "configs" / "sim.toml"
# Candidates per decision: K are sampled in one batch, and its time grows with K; the paper
# and every shipped config use 10, and the panel offers up to this.
MAX_K = 64
# The UR5 reaches 0.85 m from its shoulder (0.089 m above the base); with a tool of up to
# ~0.25 m nothing the TCP can reach lies farther than this from the base origin.
MAX_REACH_M = 1.2
# UR's data sheet gives a UR5's typical tool speed as 1 m/s; a step clamp above what one
# action's time allows at that speed clamps nothing a policy should ask for.
MAX_TCP_SPEED_M_S = 1.0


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
    """An OpenCV source (device index, device path, video file or named pipe), the resolution frames are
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
    teleop: TeleopConfig = field(default_factory=TeleopConfig)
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
        t = self.loop
        if t.on_halt not in ON_HALT:
            raise ValueError(f"{where}: [loop] on_halt: expected one of {ON_HALT}, got {t.on_halt!r}")
        for name in ("decision_dt_s", "max_frame_age_s", "decision_timeout_s"):
            _check_number(where, "loop", name, getattr(t, name), 0.0, low_open=True, unit="s")
        _check_number(where, "loop", "halt_timeout_s", t.halt_timeout_s, 0.0, unit="s (0: forever)")
        for name in ("max_hold_steps", "actions_per_decision"):
            _check_number(where, "loop", name, getattr(t, name), 1, integer=True)
        # Every policy here reads images; without a camera each decision is a policy error.
        if not t.cameras or len(set(t.cameras)) != len(t.cameras):
            raise ValueError(f"{where}: [loop] cameras: expected distinct camera names, at least one "
                             f"(e.g. {list(CAMERAS)}), got {list(t.cameras)}")
        p = self.policy
        if p.kind == "remote":
            _check_number(where, "policy", "port", p.port, 1, 65535, integer=True)
            for name in ("timeout_s", "connect_timeout_s"):
                _check_number(where, "policy", name, getattr(p, name), 0.0, low_open=True, unit="s")
            if not p.timeout_s < t.decision_timeout_s:
                raise ValueError(f"{where}: [policy] timeout_s ({p.timeout_s} s) must be below [loop] decision_timeout_s "
                                 f"({t.decision_timeout_s} s), or the watchdog halts before a late reply holds")
            _check_number(where, "policy", "latent_steps", p.latent_steps, 1, integer=True)
        r = self.reliability
        if r.mode not in SELECTION_MODES:
            raise ValueError(f"{where}: [reliability] mode: expected one of {SELECTION_MODES}, got {r.mode!r}")
        _check_number(where, "reliability", "k", r.k, 1, MAX_K, integer=True)
        if r.smd_threshold is not None:
            _check_number(where, "reliability", "smd_threshold", r.smd_threshold, 0.0, low_open=True)
        s = self.safety
        _check_number(where, "safety", "max_step_m", s.max_step_m, 0.0, MAX_TCP_SPEED_M_S * t.decision_dt_s,
                      low_open=True, unit=f"m (the UR5's {MAX_TCP_SPEED_M_S:g} m/s tool speed × [loop] decision_dt_s)")
        _check_number(where, "safety", "max_step_rad", s.max_step_rad, 0.0, math.pi, low_open=True, unit="rad")
        for value in (*s.workspace_min_m, *s.workspace_max_m):
            _check_number(where, "safety", "workspace_min_m/max_m", value, -MAX_REACH_M, MAX_REACH_M,
                          unit="m (the UR5's reach from the base)")
        e = s.envelope
        _check_number(where, "safety.envelope", "max_radius_m", e.max_radius_m, 0.0, MAX_REACH_M,
                      low_open=True, unit="m (the UR5's reach from the base)")
        # check_sendable compares against these: a NaN or infinite bound would switch its check off.
        _check_number(where, "safety.envelope", "min_z_m", e.min_z_m, -MAX_REACH_M, MAX_REACH_M,
                      unit="m (the UR5's reach from the base)")
        for name in ("max_speed", "max_acceleration"):
            _check_number(where, "safety.envelope", name, getattr(e, name), 0.0, low_open=True)
        for name in ("servo_time_s", "lookahead_s", "gain"):
            low, high = getattr(e, name)
            _check_number(where, "safety.envelope", f"{name}[0]", low, 0.0)
            _check_number(where, "safety.envelope", f"{name}[1]", high, low)
        if len(self.kinematics.tcp_offset) != 6:
            raise ValueError(f"{where}: [kinematics] tcp_offset: expected 6 numbers [x, y, z, rx, ry, rz]")
        for value in self.kinematics.tcp_offset:
            _check_number(where, "kinematics", "tcp_offset", value, -math.inf)


def _check_number(where: str, section: str, key: str, value, low: float, high: float = math.inf, *,
                  integer: bool = False, low_open: bool = False, unit: str = "") -> None:
    """One-line ``ValueError`` naming the key unless ``value`` is a finite number (an integer
    when ``integer``; never a bool) from ``low`` (excluded when ``low_open``) to ``high``."""
    number = isinstance(value, int if integer else (int, float)) and not isinstance(value, bool)
    if number and math.isfinite(value) and (value > low if low_open else value >= low) and value <= high:
        return
    if high < math.inf:
        bounds = f" in {'(' if low_open else '['}{low:g}, {high:g}]"
    else:
        bounds = f" {'>' if low_open else '>='} {low:g}" if low > -math.inf else ""
    raise ValueError(f"{where}: [{section}] {key}: expected {'an integer' if integer else 'a finite number'}"
                     f"{bounds}{' ' + unit if unit else ''}, got {value!r}")


# The Python type of a raw TOML value that may fill a field annotated with each name.
_TOML_SCALARS = {"str": (str,), "int": (int,), "float": (int, float), "bool": (bool,), "Path": (str,),
                 "None": (type(None),)}


def _fits(annotation: str, value) -> bool:
    """Whether a raw TOML value fits a field's annotation (``float | None``, ``tuple[str, ...]``,
    ``tuple[float, float, float]``); a bool is no number. Nested tables are checked by
    :func:`_build` of their own class."""
    for option in annotation.split(" | "):
        if option.startswith("tuple["):
            items = [a.strip() for a in option[len("tuple["):-1].split(",")]
            fits = isinstance(value, list) and (
                all(_fits(items[0], v) for v in value) if items[-1] == "..."
                else len(value) == len(items) and all(_fits(a, v) for a, v in zip(items, value, strict=True)))
        else:
            scalar = _TOML_SCALARS.get(option)
            fits = scalar is None or (isinstance(value, scalar) and (option == "bool" or not isinstance(value, bool)))
        if fits:
            return True
    return False


_PATH_KEYS = {("policy", "checkpoint"), ("reliability", "cqr"), ("reliability", "smd")}


def _build(cls, values: dict, where: str, section: str, base_dir: Path):
    kwargs = toml_values(cls, values, where, section, base_dir)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{where}: [{section}] {err}") from None


def toml_values(cls, values: dict, where: str, section: str, base_dir: Path, label: str | None = None) -> dict:
    """The keyword arguments of ``cls`` from one TOML table ``values`` of ``section``: keys and
    types checked, numbers finite, paths resolved against ``base_dir``, lists made tuples.
    ``label`` names the table in messages (default ``section``; a campaign spec's overrides)."""
    label = label or section
    if not isinstance(values, dict):
        raise ValueError(f"{where}: [{label}] must be a table")
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ValueError(f"{where}: [{label}] unknown key(s) {unknown}; expected some of {sorted(known)}")
    kwargs = {}
    for key, value in values.items():
        if not _fits(known[key].type, value):
            raise ValueError(f"{where}: [{label}] {key}: expected {known[key].type}, got {value!r}")
        # TOML has nan and inf; no key of this file means anything by them (docs/conventions.md).
        if any(isinstance(v, float) and not math.isfinite(v) for v in (value if isinstance(value, list) else [value])):
            raise ValueError(f"{where}: [{label}] {key}: expected finite numbers, got {value!r}")
        if (section, key) in _PATH_KEYS and value is not None:
            value = _resolve(base_dir, value, f"{where}: [{label}] {key}")
        elif isinstance(value, list):
            value = tuple(value)
        if section == "safety" and key == "envelope":
            value = _build(Envelope, value, where, f"{label}.envelope", base_dir)
        kwargs[key] = value
    return kwargs


def _resolve(base_dir: Path, value: str, where: str) -> Path:
    if "\x00" in value:  # Path.resolve's "embedded null byte" would name neither file nor key
        raise ValueError(f"{where}: expected a path, got {value!r} (a NUL character)")
    try:
        return (base_dir / value).resolve()
    except OSError as err:  # a name too long for the file system
        raise ValueError(f"{where}: {err.strerror}: {value!r}") from None


_SECTIONS = {"robot": RobotConfig, "servo": ServoConfig, "kinematics": KinematicsConfig,
             "safety": SafetyConfig, "policy": PolicyConfig, "reliability": ReliabilityConfig,
             "loop": LoopTiming, "teleop": TeleopConfig}


def load_config(path: str | Path = DEFAULT_CONFIG) -> LoopConfig:
    """Read and validate a loop configuration file (see the module docstring)."""
    path = Path(path)
    data = read_toml(path, "configuration file")
    unknown = sorted(set(data) - set(_SECTIONS) - {"cameras"})
    if unknown:
        raise ValueError(f"{path}: unknown section(s) {unknown}; expected some of {sorted(_SECTIONS) + ['cameras']}")
    base_dir = path.resolve().parent
    kwargs = {name: _build(cls, data.get(name, {}), str(path), name, base_dir) for name, cls in _SECTIONS.items()}
    tables = data.get("cameras", {})
    if not isinstance(tables, dict):
        raise ValueError(f"{path}: [cameras] must be a table of [cameras.NAME] tables")
    cameras = {}
    for name, values in tables.items():
        if isinstance(values, dict) and isinstance(values.get("source"), str) and not values["source"].startswith("/dev/"):
            values = {**values, "source": str(_resolve(base_dir, values["source"], f"{path}: [cameras.{name}] source"))}
        cameras[name] = _build(CameraConfig, values, str(path), f"cameras.{name}", base_dir)
    cfg = LoopConfig(**kwargs, cameras=cameras, source=str(path))
    cfg.validate()
    return cfg
