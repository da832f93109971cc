"""The control box around the twin's arm: registers, IO, program, safety bookkeeping, the tick.

A UR controller holds, besides the arm, the RTDE register file (input registers written by
clients, output registers written by the running program), the IO it drives, the program
state and the safety state. The tick runs at the servo rate of the robot's series
(``ur5.CONTROL_RATE_HZ``): it runs one cycle of the uploaded control script, then builds the values of the
output recipes that are due and offers one data package to each started RTDE client.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

from reconvla_ur5.robot import interface as I
from reconvla_ur5.robot import ur5
from reconvla_ur5.twin.constants import CONTROLLER_VERSION
from reconvla_ur5.twin.server import protocol as P
from reconvla_ur5.twin.server.net import Connection
from reconvla_ur5.twin.server.script import ControlScript
from reconvla_ur5.twin.server.twin_port import TwinPort

log = logging.getLogger(__name__)

# robot_status_bits and safety_status_bits (UR's RTDE guide).
ROBOT_STATUS_POWER_ON = 1 << 0
ROBOT_STATUS_PROGRAM_RUNNING = 1 << 1
SAFETY_BIT = {1: 0, 2: 1, 3: 2, 4: 3, 5: 4, 6: 5, 7: 6}  # safety mode -> bit
SAFETY_STATUS_EMERGENCY_STOPPED = 1 << 7
JOINT_MODE_RUNNING = 253
JOINT_MODE_IDLE = 250
JOINT_MODE_POWER_OFF = 239

# Constant readings of a healthy, idle controller for variables the twin does not simulate.
NOMINAL_VALUES: dict[str, object] = {
    "actual_main_voltage": 48.0, "actual_joint_voltage": [48.0] * 6,
    "joint_temperatures": [30.0] * 6, "tool_temperature": 30.0, "tool_output_voltage": 24,
    "actual_execution_time": 0.2, "tool_mode": 255,
}


@dataclass
class Stream:
    """One output recipe of one started client, sent every ``divisor`` ticks; ``getters``
    produce its values in recipe order."""

    conn: Connection
    recipe: P.Recipe
    divisor: int
    getters: list[Callable[[dict], object]]


@dataclass
class Session:
    """What one RTDE connection set up: its output and input recipes by id."""

    conn: Connection
    outputs: dict[int, P.Recipe] = field(default_factory=dict)
    inputs: dict[int, P.Recipe] = field(default_factory=dict)


class ControlBox:
    """Registers, IO, program and safety state of one twin, and the tick thread.

    All state is guarded by ``lock`` (the RTDE readers write inputs, the dashboard changes
    modes, the tick reads everything).
    """

    def __init__(self, twin: TwinPort, series: str = "e", unlock_delay_s: float = ur5.UNLOCK_DELAY_S):
        if series not in CONTROLLER_VERSION:
            raise ValueError(f"--series: expected 'cb' or 'e', got {series!r}")
        self.twin = twin
        self.series = series
        self.rate_hz = ur5.CONTROL_RATE_HZ[series]
        self.controller_version = CONTROLLER_VERSION[series]
        self.unlock_delay_s = unlock_delay_s
        self.lock = threading.RLock()
        self.in_int = [0] * P.N_INT_REGISTERS
        self.in_double = [0.0] * P.N_DOUBLE_REGISTERS
        self.in_bits = 0
        self.out_int = [0] * P.N_INT_REGISTERS
        self.out_double = [0.0] * P.N_DOUBLE_REGISTERS
        self.out_bits = 0
        self.standard_do = 0
        self.configurable_do = 0
        self.tool_do = 0
        self.analog_out = [0.0, 0.0]
        self.analog_out_types = 0  # bit per output: 0 current, 1 voltage
        self.speed_fraction = 1.0  # the speed slider (RTDEIOInterface.setSpeedSlider)
        self.external_wrench = [0.0] * 6
        self.owners: dict[str, int] = {}  # input field -> id of the connection holding it
        self.program: ControlScript | None = None
        self.loaded_program: str | None = None
        self.urp_playing = False
        self.protective_stop_since: float | None = None
        self._estop_seen = False  # logged once per press
        self._field_update_s: dict[str, float] = {}
        self._watchdog: tuple[str, float] | None = None
        self._streams: list[Stream] = []
        self._getters: dict[str, Callable[[dict], object]] = {}
        self._start_s = time.monotonic()
        self.tick_count = 0
        self.late_ticks = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="control-box-tick", daemon=True)

    # --- lifecycle ------------------------------------------------------------------------

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        log.info("control box: %d ticks at %.0f Hz, %d late", self.tick_count, self.rate_hz, self.late_ticks)

    def _run(self) -> None:
        dt = 1.0 / self.rate_hz
        next_t = time.perf_counter()
        while not self._stop.is_set():
            try:
                self.tick()
            except Exception:  # keep the controller alive; a tick bug is logged, not fatal
                log.exception("tick failed")
            next_t += dt
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            else:
                self.late_ticks += 1
                if delay < -5 * dt:  # far behind (machine stalled): resynchronise, do not burst
                    next_t = time.perf_counter()

    # --- program --------------------------------------------------------------------------

    @property
    def runtime_state(self) -> int:
        playing = (self.program is not None and self.program.running) or self.urp_playing
        return I.RUNTIME_STATE_PLAYING if playing else I.RUNTIME_STATE_STOPPED

    def can_run_program(self) -> tuple[bool, str]:
        """Whether a program may start now, and why not."""
        if self.twin.emergency_stopped():
            return False, "robot is in an emergency stop"
        if self.twin.protective_stopped():
            return False, (f"robot is in a protective stop ({self.twin.protective_stop_reason()}); "
                           "unlock it on the dashboard first")
        if self.twin.robot_mode() != I.ROBOT_MODE_RUNNING:
            return False, "robot is not running (power on and release the brakes)"
        return True, ""

    def run_control_script(self, offset: int) -> bool:
        """A new ur_rtde control script arrived: it replaces whatever program runs."""
        with self.lock:
            self.stop_program("replaced by a new script")
            ok, why = self.can_run_program()
            if not ok:
                log.warning("control script not started: %s", why)
                return False
            if not self.twin.program_started():
                log.warning("control script not started: the twin's controller refused it")
                return False
            self.program = ControlScript(self, offset)
            return True

    def stop_program(self, reason: str) -> None:
        with self.lock:
            # A script that halted itself this cycle (stopScript, a refused command) ran until now:
            # the twin's controller must stop too.
            was_running = self.program is not None or self.urp_playing
            if self.program is not None:
                self.program.halt(reason)
                self.program = None
            self.urp_playing = False
            self._watchdog = None
            if was_running:
                self.twin.program_stopped()

    def set_watchdog(self, field_name: str, min_frequency_hz: float) -> None:
        with self.lock:
            self._watchdog = (field_name, float(min_frequency_hz)) if min_frequency_hz > 0 else None
            self._field_update_s[field_name] = time.monotonic()

    # --- RTDE sessions --------------------------------------------------------------------

    def setup_inputs(self, session: Session, names: list[str]) -> tuple[int, list[str]]:
        """An input recipe: ``(id, types)``; id 0 with ``IN_USE``/``NOT_FOUND`` entries on refusal.

        A field is owned by the first connection that sets it up and released when that
        connection closes; another connection asking for it gets ``IN_USE`` (as on a real
        controller, where ur_rtde then throws).
        """
        key = id(session)
        with self.lock:
            types = []
            for name in names:
                if name not in P.INPUT_TYPES:
                    types.append(P.NOT_FOUND)
                elif self.owners.get(name, key) != key:
                    types.append(P.IN_USE)
                else:
                    types.append(P.INPUT_TYPES[name])
            if any(t in (P.NOT_FOUND, P.IN_USE) for t in types):
                return 0, types
            for name in names:
                self.owners[name] = key
            recipe_id = len(session.inputs) + 1
            session.inputs[recipe_id] = P.Recipe(recipe_id, names, types)
            return recipe_id, types

    def setup_outputs(self, session: Session, names: list[str], frequency_hz: float) -> tuple[int, list[str]]:
        """An output recipe: ``(id, types)``; id 0 (not accepted) for an unknown name, a frequency
        above the controller's rate, or a data package larger than an RTDE frame can hold."""
        types = [P.OUTPUT_TYPES.get(name, P.NOT_FOUND) for name in names]
        if P.NOT_FOUND in types or not 0 < frequency_hz <= self.rate_hz:
            return 0, types
        recipe = P.Recipe(len(session.outputs) + 1, names, types, frequency_hz)
        if recipe.frame_bytes > P.MAX_FRAME_BYTES:
            log.warning("%s: output recipe refused: its data package of %d bytes exceeds an RTDE frame (%d)",
                        session.conn.peer, recipe.frame_bytes, P.MAX_FRAME_BYTES)
            return 0, types
        session.outputs[recipe.id] = recipe
        return recipe.id, types

    def start_session(self, session: Session) -> bool:
        with self.lock:
            if not session.outputs:
                return False
            self._streams = [s for s in self._streams if s.conn is not session.conn]
            for recipe in session.outputs.values():
                divisor = max(1, round(self.rate_hz / recipe.frequency_hz))
                getters = [self._getter(name) for name in recipe.names]
                self._streams.append(Stream(session.conn, recipe, divisor, getters))
            return True

    def pause_session(self, session: Session) -> None:
        with self.lock:
            self._streams = [s for s in self._streams if s.conn is not session.conn]

    def end_session(self, session: Session) -> None:
        key = id(session)
        with self.lock:
            self.pause_session(session)
            self.owners = {name: owner for name, owner in self.owners.items() if owner != key}

    def write_inputs(self, session: Session, recipe_id: int, payload: bytes) -> None:
        """A data package from a client: store its fields (masks applied) in the box."""
        recipe = session.inputs.get(recipe_id)
        if recipe is None:
            return  # ur_rtde never sends for an unknown recipe; a real controller ignores it
        values = recipe.unpack(payload)
        now = time.monotonic()
        with self.lock:
            for name, value in values.items():
                self._field_update_s[name] = now
                if name.startswith("input_int_register_"):
                    self.in_int[int(name.rsplit("_", 1)[1])] = value
                elif name.startswith("input_double_register_"):
                    self.in_double[int(name.rsplit("_", 1)[1])] = value
                elif name == "input_bit_registers0_to_31":
                    self.in_bits = (self.in_bits & ~0xFFFFFFFF) | value
                elif name == "input_bit_registers32_to_63":
                    self.in_bits = (self.in_bits & ~(0xFFFFFFFF << 32)) | (value << 32)
                elif name.startswith("input_bit_register_"):
                    bit = 1 << int(name.rsplit("_", 1)[1])
                    self.in_bits = (self.in_bits | bit) if value else (self.in_bits & ~bit)
                elif name == "external_force_torque":
                    self.external_wrench = list(value)
            self._apply_io(values)

    def _apply_io(self, values: dict) -> None:
        def masked(current: int, mask_name: str, value_name: str) -> int:
            mask = values.get(mask_name, 0)
            return (current & ~mask) | (values.get(value_name, 0) & mask)

        self.standard_do = masked(self.standard_do, "standard_digital_output_mask", "standard_digital_output")
        self.configurable_do = masked(self.configurable_do, "configurable_digital_output_mask",
                                      "configurable_digital_output")
        self.tool_do = masked(self.tool_do, "tool_digital_output_mask", "tool_digital_output") & 0b11
        amask = values.get("standard_analog_output_mask", 0)
        if amask:
            atype = values.get("standard_analog_output_type", 0)
            for k in range(2):
                if amask & (1 << k):
                    self.analog_out[k] = float(values.get(f"standard_analog_output_{k}", 0.0))
                    self.analog_out_types = (self.analog_out_types & ~(1 << k)) | (atype & (1 << k))
        if values.get("speed_slider_mask", 0) == 1:
            fraction = float(values.get("speed_slider_fraction", 1.0))
            if 0.0 <= fraction <= 1.0:
                # Reported in the stream and applied by the script to moves and speeds it starts.
                self.speed_fraction = fraction

    # --- the tick -------------------------------------------------------------------------

    def refresh_safety(self) -> None:
        """Notice a protective / emergency stop or a program the twin ended (lock held): the
        program stops at once, and the unlock delay counts from the first sighting."""
        now = time.monotonic()
        stopped = self.twin.protective_stopped()
        if stopped and self.protective_stop_since is None:
            self.protective_stop_since = now
            # PolyScope's log line for it (without its C-codes); once per stop.
            log.warning("Protective stop: %s", self.twin.protective_stop_reason())
        elif not stopped:
            self.protective_stop_since = None
        estop = self.twin.emergency_stopped()
        if estop and not self._estop_seen:
            log.warning("Emergency stop: the robot's emergency stop button is pressed")
        self._estop_seen = estop
        if self.runtime_state != I.RUNTIME_STATE_PLAYING:
            return
        if stopped or estop:
            self.stop_program("protective or emergency stop")
        elif not self.twin.program_running():
            self.stop_program("the twin's controller ended the program")
        elif self._watchdog is not None:
            name, freq = self._watchdog
            if now - self._field_update_s.get(name, now) > 1.0 / freq:
                self.stop_program(f"RTDE watchdog: no update of {name} within {1.0 / freq:.3f} s")

    def tick(self) -> None:
        with self.lock:
            self.tick_count += 1
            self.refresh_safety()
            self._cycle_program()
            frames = self._due_frames()
        for conn, data in frames:
            conn.offer(data)

    def _cycle_program(self) -> None:
        program = self.program
        if program is None:
            return
        try:
            program.cycle()
        except Exception:  # a failing command ends the program, not the tick every client's stream needs
            log.exception("control script: runtime error")
            program.halt("runtime error")
        if self.program is program and not program.running:
            self.stop_program("script ended")

    def _due_frames(self) -> list[tuple[Connection, bytes]]:
        """The data package frames of the streams due this tick. A stream that fails closes its
        own connection; the others' packages go out as usual."""
        cache: dict[str, object] = {}  # one per tick: every twin getter runs once, however many clients
        frames, failed = [], []
        for stream in self._streams:
            if self.tick_count % stream.divisor:
                continue
            try:
                payload = stream.recipe.pack([get(cache) for get in stream.getters])
                frames.append((stream.conn, P.frame(P.DATA_PACKAGE, payload)))
            except Exception:
                log.exception("%s: output recipe %d failed; closing that connection", stream.conn.peer,
                              stream.recipe.id)
                failed.append(stream.conn)
        if failed:
            self._streams = [s for s in self._streams if s.conn not in failed]
            frames = [(conn, data) for conn, data in frames if conn not in failed]
            for conn in failed:
                conn.close()
        return frames

    def values(self, names) -> dict[str, object]:
        """Current values of the named output variables, as the next data package holds them."""
        cache: dict[str, object] = {}
        with self.lock:
            return {name: self._getter(name)(cache) for name in names}

    def _getter(self, name: str) -> Callable[[dict], object]:
        getter = self._getters.get(name)
        if getter is None:
            getter = self._getters[name] = self._make_getter(name)
        return getter

    def _make_getter(self, name: str) -> Callable[[dict], object]:  # noqa: C901 - one case per variable
        twin = self.twin

        def from_twin(key: str, fn: Callable[[], object]) -> Callable[[dict], object]:
            def get(cache: dict) -> object:
                if key not in cache:
                    cache[key] = fn()
                return cache[key]
            return get

        mode = from_twin("mode", twin.robot_mode)
        safety = from_twin("safety", twin.safety_mode)
        index = name.rsplit("_", 1)[-1]
        if name.startswith("output_int_register_"):
            return lambda cache, i=int(index): self.out_int[i]
        if name.startswith("output_double_register_"):
            return lambda cache, i=int(index): self.out_double[i]
        if name.startswith("input_int_register_"):
            return lambda cache, i=int(index): self.in_int[i]
        if name.startswith("input_double_register_"):
            return lambda cache, i=int(index): self.in_double[i]
        if name.endswith("_bit_registers0_to_31") or name.endswith("_bit_registers32_to_63"):
            shift = 0 if name.endswith("0_to_31") else 32
            if name.startswith("output"):
                return lambda cache: (self.out_bits >> shift) & 0xFFFFFFFF
            return lambda cache: (self.in_bits >> shift) & 0xFFFFFFFF
        if "_bit_register_" in name:
            if name.startswith("output"):
                return lambda cache, i=int(index): bool((self.out_bits >> i) & 1)
            return lambda cache, i=int(index): bool((self.in_bits >> i) & 1)
        table: dict[str, Callable[[dict], object]] = {
            "timestamp": lambda cache: time.monotonic() - self._start_s,
            "actual_q": from_twin("q", twin.actual_q),
            "actual_qd": from_twin("qd", twin.actual_qd),
            "target_q": from_twin("tq", twin.target_q),
            "target_qd": from_twin("tqd", twin.target_qd),
            "actual_TCP_pose": from_twin("pose", twin.actual_tcp_pose),
            "actual_TCP_speed": from_twin("speed", twin.actual_tcp_speed),
            "target_TCP_pose": from_twin("tpose", twin.target_tcp_pose),
            # The twin has no target twist; its servos track closely, so the actual one stands in.
            "target_TCP_speed": from_twin("speed", twin.actual_tcp_speed),
            "actual_TCP_force": from_twin("force", twin.actual_tcp_force),
            "robot_mode": mode,
            "safety_mode": safety,
            "safety_status": safety,
            "runtime_state": lambda cache: self.runtime_state,
            "robot_status_bits": lambda cache: self._robot_status_bits(mode(cache)),
            "safety_status_bits": lambda cache: self._safety_status_bits(safety(cache)),
            "joint_mode": lambda cache: [self._joint_mode(mode(cache))] * 6,
            "speed_scaling": lambda cache: self.speed_fraction * twin.speed_scaling(),
            "target_speed_fraction": lambda cache: self.speed_fraction,
            "actual_digital_output_bits": lambda cache: (self.standard_do | (self.configurable_do << 8)
                                                         | (self.tool_do << 16)),
            "standard_analog_output0": lambda cache: self.analog_out[0],
            "standard_analog_output1": lambda cache: self.analog_out[1],
            "analog_io_types": lambda cache: self.analog_out_types << 2,
            "actual_robot_voltage": lambda cache: 48.0 if mode(cache) > I.ROBOT_MODE_POWER_OFF else 0.0,
            "ft_raw_wrench": lambda cache: list(self.external_wrench),
        }
        if name in table:
            return table[name]
        if name in NOMINAL_VALUES:
            value = NOMINAL_VALUES[name]
            return lambda cache: value
        # What the twin does not model (currents, euromap, accelerometer…): zeros of the
        # variable's shape, listed in docs/twin-server.md.
        type_name = P.OUTPUT_TYPES[name]
        if type_name in P.VECTOR_TYPES:
            zero = [0.0 if type_name.endswith("D") else 0] * int(P.TYPE_FORMATS[type_name][0])
            return lambda cache: zero
        zero = 0.0 if type_name == "DOUBLE" else (False if type_name == "BOOL" else 0)
        return lambda cache: zero

    def _robot_status_bits(self, robot_mode: int) -> int:
        bits = ROBOT_STATUS_POWER_ON if robot_mode > I.ROBOT_MODE_POWER_OFF else 0
        if self.runtime_state == I.RUNTIME_STATE_PLAYING:
            bits |= ROBOT_STATUS_PROGRAM_RUNNING
        return bits

    def _safety_status_bits(self, safety_mode: int) -> int:
        bits = 1 << SAFETY_BIT.get(safety_mode, 0)
        if self.twin.protective_stopped():
            bits |= 1 << SAFETY_BIT[I.SAFETY_MODE_PROTECTIVE_STOP]
        if self.twin.emergency_stopped():
            bits |= SAFETY_STATUS_EMERGENCY_STOPPED | (1 << SAFETY_BIT[I.SAFETY_MODE_ROBOT_EMERGENCY_STOP])
        return bits

    @staticmethod
    def _joint_mode(robot_mode: int) -> int:
        if robot_mode == I.ROBOT_MODE_RUNNING:
            return JOINT_MODE_RUNNING
        return JOINT_MODE_IDLE if robot_mode > I.ROBOT_MODE_POWER_OFF else JOINT_MODE_POWER_OFF
