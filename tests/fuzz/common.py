"""What the fuzz properties share: value strategies, a TOML writer, the error and safety checks.

The property of every file and flag a user hands the program (docs/conventions.md, "What bad
input gets"): a ``ValueError`` of one line naming the file (or the flag), or a value the
documentation accepts — never another exception type, never a loaded configuration whose
safety numbers are off, never an existing file changed.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from pathlib import Path

from hypothesis import settings
from hypothesis import strategies as st

from reconvla_ur5.files import REPO_ROOT

NASTY_FLOATS = (math.nan, math.inf, -math.inf, -0.0, 0.0, 1e-300, 5e-324, 1e300, -1e300, 1.7976931348623157e308)
NASTY_INTS = (0, -1, 1, 2, 64, 65, 65535, 65536, 2**31 - 1, 2**31, 2**63 - 1, -(2**63))
NASTY_TEXT = ("", " ", "twin", "ur5", "cqr", "enforce", "observe", "abort", "wait", "compact", "remote", "scene",
              "../nowhere", "/dev/null", "C:\\x", "\u00e9\u4e2d", "a" * 300, "nan", "1e3", "true")


def examples(ci: int) -> int:
    """Examples for an expensive property: ``ci`` under the CI profile, scaled like the
    profile's default (25 in CI) elsewhere — 2000/25 = 80× in the long profile."""
    return max(1, round(ci * settings.default.max_examples / 25))


scalars = st.one_of(
    st.sampled_from(NASTY_FLOATS), st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-3.0, max_value=3.0), st.sampled_from(NASTY_INTS), st.integers(-(2**63), 2**63 - 1),
    st.booleans(), st.sampled_from(NASTY_TEXT), st.text(max_size=10))
keys = st.one_of(st.sampled_from(("kind", "mode", "k", "host", "x", "", "-", "a b", "\u00e9")),
                 st.text(min_size=1, max_size=8))
# A value of the wrong type, non-finite, out of range, or plausible: whatever a typo can make.
values = st.one_of(scalars, st.lists(scalars, max_size=7), st.dictionaries(keys, scalars, max_size=3))


# --------------------------------------------------------------------------- TOML writing
_BARE = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(k: str) -> str:
    return k if _BARE.match(k) else _string(k)


def _string(s: str) -> str:
    out = json.dumps(s, ensure_ascii=False)
    return out.replace("\x7f", "\\u007f")  # TOML escapes DEL too; JSON does not


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"no TOML for {v!r}")


def toml_dumps(data: dict, prefix: str = "") -> str:
    """TOML text of ``data`` (tables as ``[a.b]`` sections, everything else inline)."""
    lines = [f"{_key(k)} = {_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    text = "\n".join(lines) + ("\n" if lines else "")
    for k, v in data.items():
        if isinstance(v, dict):
            name = f"{prefix}.{_key(k)}" if prefix else _key(k)
            text += f"\n[{name}]\n" + toml_dumps(v, name)
    return text


# --------------------------------------------------------------------------- mutations
@st.composite
def mutated_tree(draw, base: dict, extra_keys: dict[str, tuple[str, ...]] | None = None, max_edits: int = 3) -> dict:
    """``base`` (a parsed TOML / JSON tree) with 1..``max_edits`` edits: a key set to a random
    value, a key or a table deleted, an unknown key or table added. ``extra_keys``: per table
    path ("" for the top level, "safety" …), keys the file may hold that ``base`` lacks."""
    tree = json.loads(json.dumps(base))  # a deep copy
    for _ in range(draw(st.integers(1, max_edits))):
        tables = [("", tree)]
        stack = [("", tree)]
        while stack:
            path, table = stack.pop()
            for k, v in table.items():
                if isinstance(v, dict):
                    sub = f"{path}.{k}" if path else k
                    tables.append((sub, v))
                    stack.append((sub, v))
        path, table = draw(st.sampled_from(tables))
        known = sorted(set(table) | set((extra_keys or {}).get(path, ())))
        action = draw(st.sampled_from(("set", "set", "set", "delete", "unknown")))
        if action == "delete" and table:
            del table[draw(st.sampled_from(sorted(table)))]
        elif action == "unknown":
            table[draw(keys)] = draw(values)
        elif known:
            key = draw(st.sampled_from(known))
            old = table.get(key)
            if isinstance(old, list) and old and draw(st.booleans()):
                # one element of a list, or the list one element longer / shorter
                i = draw(st.integers(0, len(old) - 1))
                new = list(old)
                choice = draw(st.sampled_from(("item", "longer", "shorter")))
                if choice == "item":
                    new[i] = draw(scalars)
                elif choice == "longer":
                    new.append(draw(scalars))
                else:
                    del new[i]
                table[key] = new
            elif (isinstance(old, (int, float)) and not isinstance(old, bool) and abs(old) < 1e300
                  and draw(st.booleans())):  # near the old value (abs(nan) < 1e300 is False)
                table[key] = draw(st.one_of(st.sampled_from((old * 10, -old, old / 1e6, old + 1, old - 1)),
                                            st.floats(-float(abs(old)) * 4 - 1, float(abs(old)) * 4 + 1)))
            else:
                table[key] = draw(values)
    return tree


@st.composite
def corrupted_bytes(draw, data: bytes) -> bytes:
    """``data`` cut short, with bytes replaced or inserted, nested ``[[[[…`` past any parser's depth,
    or a number of more digits than Python converts."""
    kind = draw(st.sampled_from(("truncate", "flip", "insert", "nest", "bignum", "empty", "binary")))
    if kind == "truncate":
        return data[:draw(st.integers(0, max(0, len(data) - 1)))]
    if kind == "flip":
        out = bytearray(data)
        for _ in range(draw(st.integers(1, 8))):
            out[draw(st.integers(0, len(out) - 1))] = draw(st.integers(0, 255))
        return bytes(out)
    if kind == "insert":
        at = draw(st.integers(0, len(data)))
        return data[:at] + draw(st.binary(min_size=1, max_size=16)) + data[at:]
    if kind == "nest":
        depth = draw(st.sampled_from((600, 2000, 20000)))
        return (b"x = " if draw(st.booleans()) else b"") + b"[" * depth + b"]" * depth
    if kind == "bignum":  # past Python's 4300-digit limit of int(str): a plain ValueError out of the parser
        number = b"1" * draw(st.sampled_from((4301, 5000)))
        return number if draw(st.booleans()) else b"x = " + number + b"\n" + data
    if kind == "empty":
        return b""
    return draw(st.binary(max_size=64))


# --------------------------------------------------------------------------- the checks
def assert_one_line_error(err: BaseException, *names) -> None:
    """A ``ValueError`` of one line that names one of ``names`` (a file, a folder, a flag)."""
    # FileNotFoundError: a missing checkpoint file, as policy/compact.py documents it.
    assert isinstance(err, ValueError) or type(err) is FileNotFoundError, \
        f"{type(err).__name__} instead of a ValueError: {err}"
    text = str(err)
    assert text and "\n" not in text, f"not one line: {text!r}"
    assert any(str(n) in text for n in names), f"{text!r} names none of {[str(n) for n in names]}"


def finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def assert_safe_config(cfg) -> None:
    """What a loaded loop configuration must be (docs/conventions.md, control/config.py): every
    number finite, timeouts positive, workspace and envelope within the UR5's reach, step clamps
    within what one action may move, K within bounds, cameras named."""
    from reconvla_ur5.control.config import (
        MAX_K,
        MAX_REACH_M,
        MAX_TCP_SPEED_M_S,
        ON_HALT,
        POLICY_KINDS,
        ROBOT_KINDS,
    )
    from reconvla_ur5.reliability.selection import MODES
    from reconvla_ur5.robot.safety import MODES as SAFETY_MODES

    def numbers(obj, where=""):
        for name, value in vars(obj).items():
            if isinstance(value, (list, tuple)):
                for v in value:
                    if isinstance(v, float):
                        yield f"{where}{name}", v
            elif isinstance(value, float):
                yield f"{where}{name}", value

    for section in (cfg.robot, cfg.servo, cfg.kinematics, cfg.safety, cfg.safety.envelope, cfg.policy,
                    cfg.reliability, cfg.loop, *cfg.cameras.values()):
        for name, v in numbers(section, f"{type(section).__name__}."):
            assert math.isfinite(v), f"{name} = {v} loaded"
    t = cfg.loop
    assert t.decision_dt_s > 0 and t.max_frame_age_s > 0 and t.decision_timeout_s > 0 and t.halt_timeout_s >= 0
    assert isinstance(t.max_hold_steps, int) and t.max_hold_steps >= 1
    assert isinstance(t.actions_per_decision, int) and t.actions_per_decision >= 1
    assert t.cameras and len(set(t.cameras)) == len(t.cameras) and all(isinstance(c, str) for c in t.cameras)
    assert t.on_halt in ON_HALT
    assert cfg.robot.kind in ROBOT_KINDS and (cfg.robot.kind != "ur5" or cfg.robot.host)
    p = cfg.policy
    assert p.kind in POLICY_KINDS
    if p.kind == "remote":
        assert 1 <= p.port <= 65535 and 0 < p.timeout_s < t.decision_timeout_s and p.connect_timeout_s > 0
    r = cfg.reliability
    assert r.mode in MODES and isinstance(r.k, int) and not isinstance(r.k, bool) and 1 <= r.k <= MAX_K
    assert isinstance(r.smd_gate, bool)
    assert r.smd_threshold is None or (finite(r.smd_threshold) and r.smd_threshold > 0)
    s = cfg.safety
    assert s.mode in SAFETY_MODES
    assert 0 < s.max_step_m <= MAX_TCP_SPEED_M_S * t.decision_dt_s and 0 < s.max_step_rad <= math.pi
    for lo, hi in zip(s.workspace_min_m, s.workspace_max_m, strict=True):
        assert -MAX_REACH_M <= lo < hi <= MAX_REACH_M
    e = s.envelope
    assert 0 < e.max_radius_m <= MAX_REACH_M and -MAX_REACH_M <= e.min_z_m <= MAX_REACH_M
    assert e.max_speed > 0 and e.max_acceleration > 0
    for lo, hi in (e.servo_time_s, e.lookahead_s, e.gain):
        assert 0 <= lo <= hi
    assert len(cfg.kinematics.tcp_offset) == 6
    assert cfg.servo.rate_hz > 0 and 0 < cfg.servo.stop_deceleration <= 40


def snapshot(folder: Path) -> dict[str, str]:
    """Path → sha256 of every file under ``folder`` (to show nothing was changed)."""
    folder = Path(folder)
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def absolute_paths(tree: dict, section_keys: dict[str, tuple[str, ...]], base: Path) -> dict:
    """A copy of a parsed file whose relative path values (``section_keys``: table → keys) are
    made absolute against ``base``, so the copy can live in a temporary folder."""
    tree = json.loads(json.dumps(tree))
    for section, names in section_keys.items():
        table = tree if section == "" else tree.get(section, {})
        for name in names:
            if isinstance(table.get(name), str):
                table[name] = str((base / table[name]).resolve())
    return tree


__all__ = ["REPO_ROOT", "absolute_paths", "assert_one_line_error", "assert_safe_config", "corrupted_bytes",
           "examples", "finite", "mutated_tree", "scalars", "snapshot", "toml_dumps", "values"]
