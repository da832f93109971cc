"""RTDE wire format (protocol version 2): framing, message types and the variable type table.

A frame is ``>HB`` (total size including the 3 header bytes, message type) followed by a
big-endian payload. The type table is UR's RTDE guide's (PolyScope 5.x / 3.15): a name the
table lacks is answered ``NOT_FOUND``, which ur_rtde turns into an exception, so it must hold
every name ur_rtde 1.6.5 asks for (its receive interface's 58 defaults, its control
interface's registers, its IO interface's masks).
"""

from __future__ import annotations

import struct

HEADER = struct.Struct(">HB")
MAX_FRAME_BYTES = 65535

# Message types (ASCII letters on the wire).
REQUEST_PROTOCOL_VERSION = ord("V")
GET_URCONTROL_VERSION = ord("v")
TEXT_MESSAGE = ord("M")
DATA_PACKAGE = ord("U")
CONTROL_PACKAGE_SETUP_OUTPUTS = ord("O")
CONTROL_PACKAGE_SETUP_INPUTS = ord("I")
CONTROL_PACKAGE_START = ord("S")
CONTROL_PACKAGE_PAUSE = ord("P")

PROTOCOL_VERSION = 2

# Field type -> struct format (big-endian is applied by the packer).
TYPE_FORMATS = {
    "VECTOR6D": "6d", "VECTOR3D": "3d", "VECTOR6INT32": "6i", "VECTOR6UINT32": "6I",
    "DOUBLE": "d", "UINT64": "Q", "UINT32": "I", "INT32": "i", "UINT8": "B", "BOOL": "?",
}
VECTOR_TYPES = {"VECTOR6D", "VECTOR3D", "VECTOR6INT32", "VECTOR6UINT32"}

NOT_FOUND = "NOT_FOUND"
IN_USE = "IN_USE"

N_INT_REGISTERS = 48
N_DOUBLE_REGISTERS = 48
FIRST_SINGLE_BIT_REGISTER = 64
N_BIT_REGISTERS = 128


def _registers(prefix: str) -> dict[str, str]:
    """Register names shared by the output and (for inputs) the input tables."""
    names = {f"{prefix}_int_register_{i}": "INT32" for i in range(N_INT_REGISTERS)}
    names.update({f"{prefix}_double_register_{i}": "DOUBLE" for i in range(N_DOUBLE_REGISTERS)})
    names.update({f"{prefix}_bit_registers0_to_31": "UINT32", f"{prefix}_bit_registers32_to_63": "UINT32"})
    names.update({f"{prefix}_bit_register_{i}": "BOOL"
                  for i in range(FIRST_SINGLE_BIT_REGISTER, N_BIT_REGISTERS)})
    return names


# Controller -> client (output recipes). Input registers are readable as outputs too.
OUTPUT_TYPES: dict[str, str] = {
    "timestamp": "DOUBLE",
    "target_q": "VECTOR6D", "target_qd": "VECTOR6D", "target_qdd": "VECTOR6D",
    "target_current": "VECTOR6D", "target_moment": "VECTOR6D",
    "actual_q": "VECTOR6D", "actual_qd": "VECTOR6D", "actual_qdd": "VECTOR6D",
    "actual_current": "VECTOR6D", "actual_current_window": "VECTOR6D",
    "actual_current_as_torque": "VECTOR6D", "actual_moment": "VECTOR6D",
    "joint_control_output": "VECTOR6D",
    "actual_TCP_pose": "VECTOR6D", "actual_TCP_speed": "VECTOR6D", "actual_TCP_force": "VECTOR6D",
    "target_TCP_pose": "VECTOR6D", "target_TCP_speed": "VECTOR6D",
    "actual_digital_input_bits": "UINT64",
    "joint_temperatures": "VECTOR6D",
    "actual_execution_time": "DOUBLE",
    "robot_mode": "INT32", "joint_mode": "VECTOR6INT32", "safety_mode": "INT32", "safety_status": "INT32",
    "actual_tool_accelerometer": "VECTOR3D",
    "speed_scaling": "DOUBLE", "target_speed_fraction": "DOUBLE",
    "actual_momentum": "DOUBLE", "actual_main_voltage": "DOUBLE",
    "actual_robot_voltage": "DOUBLE", "actual_robot_current": "DOUBLE",
    "actual_joint_voltage": "VECTOR6D",
    "actual_digital_output_bits": "UINT64",
    "runtime_state": "UINT32",
    "elbow_position": "VECTOR3D", "elbow_velocity": "VECTOR3D",
    "robot_status_bits": "UINT32", "safety_status_bits": "UINT32",
    "analog_io_types": "UINT32",
    "standard_analog_input0": "DOUBLE", "standard_analog_input1": "DOUBLE",
    "standard_analog_output0": "DOUBLE", "standard_analog_output1": "DOUBLE",
    "io_current": "DOUBLE",
    "euromap67_input_bits": "UINT32", "euromap67_output_bits": "UINT32",
    "euromap67_24V_voltage": "DOUBLE", "euromap67_24V_current": "DOUBLE",
    "tool_mode": "UINT32", "tool_analog_input_types": "UINT32",
    "tool_analog_input0": "DOUBLE", "tool_analog_input1": "DOUBLE",
    "tool_output_voltage": "INT32", "tool_output_current": "DOUBLE", "tool_temperature": "DOUBLE",
    "tcp_force_scalar": "DOUBLE",
    "tool_output_mode": "UINT8", "tool_digital_output0_mode": "UINT8", "tool_digital_output1_mode": "UINT8",
    "payload": "DOUBLE", "payload_cog": "VECTOR3D", "payload_inertia": "VECTOR6D",
    "script_control_line": "UINT32",
    "ft_raw_wrench": "VECTOR6D",
    "joint_position_deviation_ratio": "DOUBLE", "collision_detection_ratio": "DOUBLE",
    "time_scale_source": "UINT32",
    **_registers("output"),
    **_registers("input"),
}

# Client -> controller (input recipes).
INPUT_TYPES: dict[str, str] = {
    "speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE",
    "standard_digital_output_mask": "UINT8", "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8", "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8", "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8", "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE", "standard_analog_output_1": "DOUBLE",
    "external_force_torque": "VECTOR6D",
    **_registers("input"),
}


class ProtocolError(Exception):
    """A peer sent something that is not RTDE; the connection is closed."""


def frame(msg_type: int, payload: bytes = b"") -> bytes:
    """One RTDE frame: header + payload."""
    size = HEADER.size + len(payload)
    if size > MAX_FRAME_BYTES:
        raise ValueError(f"RTDE frame of {size} bytes exceeds {MAX_FRAME_BYTES}")
    return HEADER.pack(size, msg_type) + payload


class Recipe:
    """A set-up recipe: its id, the variable names and the packer of their values."""

    def __init__(self, recipe_id: int, names: list[str], types: list[str], frequency_hz: float = 0.0):
        self.id = recipe_id
        self.names = names
        self.types = types
        self.frequency_hz = frequency_hz
        self.struct = struct.Struct(">" + "".join(TYPE_FORMATS[t] for t in types))
        self.frame_bytes = HEADER.size + 1 + self.struct.size  # one data package: header, id, values

    def pack(self, values: list) -> bytes:
        """The payload of a data package: recipe id, then the values in recipe order."""
        flat: list = []
        for value, type_name in zip(values, self.types):
            if type_name in VECTOR_TYPES:
                flat.extend(value)
            else:
                flat.append(value)
        return bytes([self.id]) + self.struct.pack(*flat)

    def unpack(self, payload: bytes) -> dict[str, object]:
        """Name -> value of a data package's body (after the recipe id byte)."""
        if len(payload) != self.struct.size:
            raise ProtocolError(f"data package for recipe {self.id}: {len(payload)} bytes, "
                                f"recipe {','.join(self.names)} needs {self.struct.size}")
        flat = self.struct.unpack(payload)
        out: dict[str, object] = {}
        i = 0
        for name, type_name in zip(self.names, self.types):
            if type_name in VECTOR_TYPES:
                n = int(TYPE_FORMATS[type_name][0])
                out[name] = list(flat[i:i + n])
                i += n
            else:
                out[name] = flat[i]
                i += 1
        return out


def parse_names(payload: bytes) -> list[str]:
    """The comma-separated variable names of a set-up request (ur_rtde ends them with a comma)."""
    try:
        text = payload.decode("ascii")
    except UnicodeDecodeError as exc:
        raise ProtocolError(f"recipe names are not ASCII: {payload[:40]!r}") from exc
    return [name.strip() for name in text.split(",") if name.strip()]
