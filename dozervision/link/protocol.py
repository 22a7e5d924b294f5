"""Serial protocol between PC2 (this package, the vision computer) and PC1 (real-time control, C).

The link is a 115200-baud 8N1 serial line. This module is pure: it turns message objects into
bytes and bytes into message objects, and counts what it rejects. It does no I/O.

Wire format
-----------
One frame on the wire is::

    0x00 | COBS( msg_id u8 | seq u16 | payload | crc16 ) | 0x00

* Integers and floats are little-endian and packed (no padding). Each message id has a FIXED
  payload length; a frame of another length is rejected.
* ``seq`` is a per-message-id counter kept by the sender, incremented by one (mod 2**16) for each
  frame of that id it sends. The receiver counts missing numbers (``seq_gaps``) and backwards
  jumps or repeats (``seq_resets``, e.g. after a peer restart).
* ``crc16`` is CRC-16/MCRF4XX (MAVLink's X.25 CRC: polynomial 0x1021 reflected = 0x8408, init
  0xFFFF, no final XOR, check value 0x6F91 for ``b"123456789"``) over msg_id, seq and payload,
  then continued over one *schema byte* of the message id (MAVLink's CRC_EXTRA idea). The schema
  byte is derived from the message's name and its fields' names and C types (see
  :func:`schema_byte`), so a peer built with another layout of a message is rejected as a CRC
  error rather than misread.
* COBS (Consistent Overhead Byte Stuffing) removes every 0x00 from the frame body, so 0x00 only
  ever delimits frames: a receiver resynchronises at the next 0x00 after any garbage. Frames
  here are shorter than 254 bytes, so COBS adds exactly one byte. Each frame is sent with a
  delimiter on both sides, so losing or corrupting one delimiter costs at most one frame.

Integrity: every error confined to the CRC-protected body with at most three flipped bits, and
every burst of at most 16 bits, is detected for certain (CRC-16 with this polynomial). A
corrupted COBS code byte moves bytes around; such frames are rejected by the COBS structure or
the fixed length in most cases and otherwise by the CRC with probability 1 - 2**-16. A
validating :class:`Decoder` (``validate=True``, as the link uses it) also rejects frames whose
field values no sender of this version produces (:func:`field_error`), which catches most of
what passes the CRC by chance (``benchmarks/bench_protocol.py`` measures both by class).

Units are in field names: ``_mm`` millimetres (world frame of the rig), ``_deg`` degrees,
``_mm_s`` millimetres per second, ``_us`` microseconds, ``_ms`` milliseconds, ``_usteps``
stepper microsteps.

The C header ``include/dozervision_protocol.h`` for PC1 is generated from these definitions by
:func:`dozervision.link.protocol_docs.c_header` (a test checks the two agree).
"""

from __future__ import annotations

import functools
import math
import operator
import struct
from binascii import crc_hqx
from collections.abc import Callable, Iterable, Mapping
from dataclasses import MISSING, dataclass, field
from dataclasses import fields as dataclass_fields
from enum import IntEnum, IntFlag
from typing import Any, ClassVar, NamedTuple, Self

__all__ = [
    "BAUD",
    "BITS_PER_BYTE_8N1",
    "CRC_SIZE",
    "HEADER_SIZE",
    "MAX_BODY_SIZE",
    "MAX_ENCODED_SIZE",
    "MESSAGES",
    "PROTOCOL_VERSION",
    "CobsError",
    "CrcError",
    "Decoder",
    "DecoderStats",
    "Encoder",
    "FieldError",
    "FieldInfo",
    "Frame",
    "Heartbeat",
    "LengthError",
    "Message",
    "MessageInfo",
    "Nack",
    "NackReason",
    "Node",
    "Pose",
    "PoseStatus",
    "Profile",
    "ProfileValid",
    "ProtocolError",
    "RigState",
    "ScanCommand",
    "ScanCtrl",
    "StepDone",
    "StepReq",
    "StepStatus",
    "UnknownIdError",
    "cobs_decode",
    "cobs_encode",
    "cobs_max_encoded_size",
    "crc16_mcrf4xx",
    "decode",
    "encode",
    "encode_payload",
    "encode_raw",
    "field_error",
    "frame_size",
    "max_rate_hz",
    "message_table",
    "schema_byte",
]

#: Version of this protocol, sent in every HEARTBEAT.
PROTOCOL_VERSION = 1
#: Default line speed of the PC1-PC2 serial link, bit/s.
BAUD = 115200
#: Bits per byte on an 8N1 line (start bit + 8 data bits + stop bit).
BITS_PER_BYTE_8N1 = 10
#: msg_id u8 + seq u16, bytes.
HEADER_SIZE = 3
#: The trailing CRC-16, bytes.
CRC_SIZE = 2
#: Frame delimiter byte.
DELIMITER = 0x00
CRC_INIT = 0xFFFF
_SEQ_MASK = 0xFFFF
_SEQ_HALF = 0x8000


# --------------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------------


class ProtocolError(ValueError):
    """A frame that cannot be accepted (raised by :func:`decode`, counted by :class:`Decoder`)."""


class CobsError(ProtocolError):
    """The COBS encoding is invalid (a code byte points past the end, or a 0x00 inside)."""


class LengthError(ProtocolError):
    """The frame's length is wrong for its message id (or too long for any message)."""


class UnknownIdError(ProtocolError):
    """The message id is not one of this protocol version's messages."""


class CrcError(ProtocolError):
    """The CRC (including the schema byte of the message id) does not match."""


class FieldError(ProtocolError):
    """The CRC matches but the field values are impossible (see :func:`field_error`)."""


# --------------------------------------------------------------------------------------------
# Enumerations
# --------------------------------------------------------------------------------------------


class Node(IntEnum):
    """Who sent a HEARTBEAT."""

    PC1 = 1  #: real-time control computer
    PC2 = 2  #: vision computer


class RigState(IntEnum):
    """State of the sender, in HEARTBEAT."""

    IDLE = 0
    TRACKING = 1
    SCANNING = 2
    FAULT = 3


class PoseStatus(IntEnum):
    """Quality of a POSE."""

    TRACKED = 0  #: both targets found, continuing the previous track
    REACQUIRED = 1  #: both targets found again after a loss (v_b restarts)
    LOST = 2  #: targets not found; every float of the POSE is NaN


class StepStatus(IntEnum):
    """PC1's answer to a STEP_REQ, in STEP_DONE."""

    OK = 0  #: moved to the target position
    DUPLICATE = 1  #: same (scan_id, frame_index) as the previous request; not moved again
    OUT_OF_SEQ = 2  #: frame_index is not the next one of the scan; not moved
    FAULT = 3  #: the stepper could not reach the target


class ScanCommand(IntEnum):
    """Command of a SCAN_CTRL."""

    START = 1
    END = 2
    ABORT = 3
    LASER_ON = 4
    LASER_OFF = 5


class NackReason(IntEnum):
    """Why a message was refused, in NACK."""

    BAD_STATE = 1  #: not allowed in the receiver's current state
    OUT_OF_RANGE = 2  #: a field value is outside the allowed range
    BUSY = 3  #: the receiver is still executing a previous request
    UNSUPPORTED = 4  #: valid frame, but the receiver does not handle this message/value


class ProfileValid(IntFlag):
    """Bits of PROFILE.valid_mask: set when the variable is known (otherwise its value is NaN)."""

    H_A = 1 << 0
    H_B = 1 << 1
    H_C = 1 << 2
    H_R_L = 1 << 3
    H_R_R = 1 << 4
    H_R = 1 << 5
    H_DR = 1 << 6


# --------------------------------------------------------------------------------------------
# CRC-16/MCRF4XX and COBS
# --------------------------------------------------------------------------------------------


def _make_crc_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x8408 if c & 1 else c >> 1
        table.append(c)
    return tuple(table)


#: 256-entry table of the reflected CRC (of the reference loop :func:`crc16_mcrf4xx_table`).
CRC_TABLE = _make_crc_table()
# Bit reversal of each byte: MCRF4XX is the bit-reflected form of the CCITT CRC that
# binascii.crc_hqx computes in C, so reflecting the data and the register gives the same CRC.
_REV8 = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))


def _rev16(x: int) -> int:
    return (_REV8[x & 0xFF] << 8) | _REV8[x >> 8]


def crc16_mcrf4xx(data: bytes | bytearray, crc: int = CRC_INIT) -> int:
    """CRC-16/MCRF4XX of ``data``, continuing from ``crc`` (init 0xFFFF, no final XOR).

    ``crc16_mcrf4xx(b + c) == crc16_mcrf4xx(c, crc16_mcrf4xx(b))``. Computed in C by
    :func:`binascii.crc_hqx` on the bit-reflected data; :func:`crc16_mcrf4xx_table` is the
    textbook table-driven loop it is tested against.
    """
    return _rev16(crc_hqx(data.translate(_REV8), _rev16(crc)))


def crc16_mcrf4xx_table(data: bytes | bytearray, crc: int = CRC_INIT) -> int:
    """Reference CRC-16/MCRF4XX: byte-wise loop over the 256-entry :data:`CRC_TABLE`."""
    table = CRC_TABLE
    for b in data:
        crc = (crc >> 8) ^ table[(crc ^ b) & 0xFF]
    return crc


def cobs_max_encoded_size(n: int) -> int:
    """Largest COBS encoding of ``n`` bytes, without delimiters, bytes."""
    return n + max(1, -(-n // 254))


def cobs_encode(data: bytes | bytearray) -> bytes:
    """COBS-encode ``data`` (standard COBS; the result contains no 0x00; no delimiters added)."""
    out = bytearray()
    segments = bytes(data).split(b"\x00")
    last = len(segments) - 1
    for k, seg in enumerate(segments):
        full_block = False
        while len(seg) >= 254:
            out.append(0xFF)
            out += seg[:254]
            seg = seg[254:]
            full_block = True
        if seg or not full_block or k != last:
            out.append(len(seg) + 1)
            out += seg
    return bytes(out)


def _cobs_decode(data: bytes) -> bytes | None:
    """COBS-decode non-empty ``data`` that contains no 0x00; None if the code bytes are invalid.

    Fast path for bodies without 254-byte blocks (all frames here): each code byte but the first
    just becomes a 0x00, so walk the code chain and zero those positions.
    """
    n = len(data)
    i = data[0]
    if i == n:  # no 0x00 in the body: one block
        return data[1:]
    if i == 0xFF:
        return _cobs_decode_general(data)
    buf = bytearray(data)
    while i < n:
        code = buf[i]
        if code == 0xFF:
            return _cobs_decode_general(data)
        buf[i] = 0
        i += code
    if i != n:
        return None
    del buf[0]
    return bytes(buf)


def _cobs_decode_general(data: bytes) -> bytes | None:
    """Reference COBS decoder (any block sizes) for non-empty ``data`` without 0x00."""
    n = len(data)
    code = data[0]
    out = bytearray()
    i = 0
    while True:
        j = i + code
        if j > n:
            return None
        out += data[i + 1 : j]
        if j == n:
            return bytes(out)
        if code != 0xFF:
            out.append(0)
        i = j
        code = data[i]


def cobs_decode(data: bytes | bytearray) -> bytes:
    """Decode one COBS block sequence (one frame without its 0x00 delimiters).

    Raises :class:`CobsError` if ``data`` is empty, contains 0x00, or a code byte points past
    the end.
    """
    data = bytes(data)
    if not data or b"\x00" in data:
        raise CobsError("COBS data must be non-empty and contain no 0x00")
    out = _cobs_decode(data)
    if out is None:
        raise CobsError("COBS code byte points past the end of the frame")
    return out


# --------------------------------------------------------------------------------------------
# Field and message definitions
# --------------------------------------------------------------------------------------------

# wire type -> (struct code, C type, size in bytes, min, max)
_WIRE_TYPES: dict[str, tuple[str, str, int, float, float]] = {
    "u8": ("B", "uint8_t", 1, 0, 0xFF),
    "u16": ("H", "uint16_t", 2, 0, 0xFFFF),
    "u32": ("I", "uint32_t", 4, 0, 0xFFFF_FFFF),
    "u64": ("Q", "uint64_t", 8, 0, 0xFFFF_FFFF_FFFF_FFFF),
    "i32": ("i", "int32_t", 4, -(1 << 31), (1 << 31) - 1),
    "f32": ("f", "float", 4, -math.inf, math.inf),
}


def _wire(
    wire_type: str,
    unit: str,
    doc: str,
    *,
    enum: type[IntEnum] | type[IntFlag] | None = None,
    default: Any = MISSING,
) -> Any:
    """A dataclass field with its wire type, unit and meaning as metadata."""
    if wire_type not in _WIRE_TYPES:
        raise ValueError(f"unknown wire type {wire_type!r}")
    md = {"wire": wire_type, "unit": unit, "doc": doc, "enum": enum}
    if default is MISSING:
        return field(metadata=md)
    return field(default=default, metadata=md)


@dataclass(frozen=True)
class FieldInfo:
    """Layout of one payload field."""

    name: str
    wire_type: str  #: u8, u16, u32, u64, i32 or f32
    c_type: str  #: the C type in the header
    offset: int  #: byte offset in the payload
    size: int  #: bytes
    unit: str  #: unit ("" for counts, ids and enums)
    doc: str  #: meaning
    enum: str | None  #: name of the IntEnum/IntFlag of the values, if any


def schema_byte(name: str, layout: Iterable[tuple[str, str]]) -> int:
    """Schema byte of a message: its name and ``(field name, wire type)`` layout, folded to 8 bits.

    The text ``"NAME ctype1 name1 ctype2 name2 ... "`` (C type names, single spaces, trailing
    space) is run through CRC-16/MCRF4XX and folded as ``(crc & 0xFF) ^ (crc >> 8)``. Renaming,
    retyping, reordering, adding or removing a field changes it (with probability 255/256).
    """
    text = name + " " + "".join(f"{_WIRE_TYPES[t][1]} {n} " for n, t in layout)
    crc = crc16_mcrf4xx(text.encode("ascii"))
    return (crc & 0xFF) ^ (crc >> 8)


class Message:
    """Base of the message classes: frozen dataclasses whose fields are the payload, in order.

    Class attributes set by registration: ``MSG_ID``, ``NAME`` (upper-case protocol name),
    ``DIRECTION`` ("PC1->PC2", "PC2->PC1" or "both"), ``FIELDS`` (:class:`FieldInfo` tuple),
    ``PAYLOAD_SIZE`` (bytes) and ``SCHEMA`` (schema byte).
    """

    MSG_ID: ClassVar[int]
    NAME: ClassVar[str]
    DIRECTION: ClassVar[str]
    FIELDS: ClassVar[tuple[FieldInfo, ...]]
    PAYLOAD_SIZE: ClassVar[int]
    SCHEMA: ClassVar[int]
    _BODY: ClassVar[struct.Struct]  # header + payload (no CRC)
    _PAYLOAD: ClassVar[struct.Struct]
    _BODY_SIZE: ClassVar[int]  # header + payload + CRC, bytes
    _SCHEMA_BYTES: ClassVar[bytes]
    _GET: ClassVar[Callable[[Any], tuple[Any, ...]]]
    _NAMES: ClassVar[tuple[str, ...]]
    _CONVERT: ClassVar[tuple[tuple[str, tuple[int, ...]], ...]]
    #: semantic check of the payload values (in field order): None if valid, else the reason
    _CHECK: ClassVar[Callable[[tuple[Any, ...]], str | None] | None] = None

    def pack(self) -> bytes:
        """The payload bytes of this message (without header and CRC)."""
        return encode_payload(self)

    @classmethod
    def unpack(cls, payload: bytes | bytearray) -> Self:
        """Message from its payload bytes (exactly ``PAYLOAD_SIZE`` long)."""
        if len(payload) != cls.PAYLOAD_SIZE:
            raise LengthError(
                f"{cls.NAME} payload is {cls.PAYLOAD_SIZE} bytes, got {len(payload)}"
            )
        return cls._from_values(cls._PAYLOAD.unpack(payload))

    @classmethod
    def _from_values(cls, values: tuple[Any, ...]) -> Self:
        # Fast construction for the decoder: the frozen dataclass __init__ only sets the fields
        # (checked at registration: no __post_init__, no __slots__), so set __dict__ directly.
        obj = _new(cls)
        d = obj.__dict__
        d.update(zip(cls._NAMES, values))  # noqa: B905 (struct gives exactly len(_NAMES))
        for name, table in cls._CONVERT:
            d[name] = table[d[name]]
        return obj


_new = object.__new__

#: Message classes by id.
MESSAGES: dict[int, type[Message]] = {}


def _enum_table(enum: type[IntEnum] | type[IntFlag]) -> tuple[int, ...]:
    """Decoded value of each u8: the enum member, or the plain int if unknown to this version.

    (An IntFlag keeps unknown bits.)
    """
    if issubclass(enum, IntFlag):
        return tuple(enum(v) for v in range(256))
    members = enum._value2member_map_
    return tuple(members.get(v, v) for v in range(256))  # type: ignore[misc]


def _register(msg_id: int, name: str, direction: str) -> Callable[[type[Message]], Any]:
    def register(cls: type[Message]) -> type[Message]:
        if msg_id in MESSAGES or not 0 < msg_id < 256:
            raise ValueError(f"bad or duplicate message id {msg_id}")
        infos = []
        convert = []
        codes = ""
        offset = 0
        if "__slots__" in cls.__dict__ or hasattr(cls, "__post_init__"):
            raise TypeError(f"{name}: Message._from_values needs plain dataclass fields")
        for f in dataclass_fields(cls):  # type: ignore[arg-type]
            wt = f.metadata["wire"]
            code, ctype, size, _, _ = _WIRE_TYPES[wt]
            enum = f.metadata["enum"]
            infos.append(
                FieldInfo(
                    f.name, wt, ctype, offset, size, f.metadata["unit"], f.metadata["doc"],
                    enum.__name__ if enum else None,
                )
            )
            if enum is not None:
                if wt != "u8":
                    raise TypeError(f"{name}.{f.name}: enum fields must be u8")
                convert.append((f.name, _enum_table(enum)))
            codes += code
            offset += size
        cls.MSG_ID = msg_id
        cls.NAME = name
        cls.DIRECTION = direction
        cls.FIELDS = tuple(infos)
        cls.PAYLOAD_SIZE = offset
        cls.SCHEMA = schema_byte(name, ((fi.name, fi.wire_type) for fi in infos))
        cls._SCHEMA_BYTES = bytes([cls.SCHEMA])
        cls._BODY = struct.Struct("<BH" + codes)
        cls._PAYLOAD = struct.Struct("<" + codes)
        cls._BODY_SIZE = HEADER_SIZE + offset + CRC_SIZE
        getter = operator.attrgetter(*(fi.name for fi in infos))
        cls._GET = getter if len(infos) > 1 else (lambda m: (getter(m),))
        cls._NAMES = tuple(fi.name for fi in infos)
        cls._CONVERT = tuple(convert)
        MESSAGES[msg_id] = cls
        return cls

    return register


@_register(0x01, "HEARTBEAT", "both")
@dataclass(frozen=True)
class Heartbeat(Message):
    """Liveness and link health, sent by both computers (e.g. at 2-10 Hz).

    The ``rx_*`` counters are the sender's receive statistics for frames from the other side,
    modulo 2**32. PC2 sends ``stepper_position_usteps = 0`` and ``last_scan_frame = -1``.
    """

    protocol_version: int = _wire("u8", "", "PROTOCOL_VERSION of the sender")
    sender: Node = _wire("u8", "", "who sends: 1 = PC1, 2 = PC2", enum=Node)
    state: RigState = _wire("u8", "", "state of the sender", enum=RigState)
    uptime_ms: int = _wire("u32", "ms", "time since the sender started, mod 2**32")
    rx_crc_errors: int = _wire("u32", "", "frames received with a bad CRC, mod 2**32")
    rx_seq_gaps: int = _wire("u32", "", "missing sequence numbers received, mod 2**32")
    rx_frames_ok: int = _wire("u32", "", "valid frames received, mod 2**32")
    stepper_position_usteps: int = _wire(
        "i32", "usteps", "PC1: stepper position; PC2: 0", default=0
    )
    last_scan_frame: int = _wire(
        "i32", "", "PC1: frame_index of the last completed step, -1 = none; PC2: -1", default=-1
    )

    @classmethod
    def from_stats(
        cls,
        stats: DecoderStats,
        *,
        state: RigState,
        uptime_ms: int,
        sender: Node = Node.PC2,
        stepper_position_usteps: int = 0,
        last_scan_frame: int = -1,
    ) -> Heartbeat:
        """HEARTBEAT carrying a decoder's counters (and uptime) reduced modulo 2**32."""
        m = 0xFFFF_FFFF
        return cls(
            PROTOCOL_VERSION, sender, state, uptime_ms & m, stats.crc_errors & m,
            stats.seq_gaps & m, stats.frames_ok & m, stepper_position_usteps, last_scan_frame,
        )


@_register(0x02, "POSE", "PC2->PC1")
@dataclass(frozen=True)
class Pose(Message):
    """Robot pose from the tracking camera, one per tracker frame (world frame, mm).

    PC1 gets the capture time in its own clock as (receive time - ``age_us``), so the two clocks
    need not be synchronised. For ``status == LOST`` every float is NaN (see :meth:`lost`).
    """

    capture_time_us: int = _wire("u64", "us", "capture time of the image, PC2 monotonic clock")
    age_us: int = _wire("u32", "us", "time from capture to sending")
    frame: int = _wire("u32", "", "tracker frame counter")
    x_c_mm: float = _wire("f32", "mm", "robot centre (large target) X")
    y_c_mm: float = _wire("f32", "mm", "robot centre (large target) Y")
    x_b_mm: float = _wire("f32", "mm", "blade edge (small target) X")
    y_b_mm: float = _wire("f32", "mm", "blade edge (small target) Y")
    heading_deg: float = _wire("f32", "deg", "atan2(y_b - y_c, x_b - x_c) (A.17), (-180, 180]")
    v_b_mm_s: float = _wire("f32", "mm/s", "velocity of x_b, backward difference")
    x_a_mm: float = _wire("f32", "mm", "x_b + delta_a along the heading")
    status: PoseStatus = _wire("u8", "", "0 tracked, 1 reacquired, 2 lost", enum=PoseStatus)

    @classmethod
    def lost(cls, capture_time_us: int, age_us: int, frame: int) -> Pose:
        """A POSE with status LOST and every float NaN."""
        nan = math.nan
        return cls(capture_time_us, age_us, frame, nan, nan, nan, nan, nan, nan, nan,
                   PoseStatus.LOST)


_PROFILE_BITS = {
    "h_a_mm": ProfileValid.H_A,
    "h_b_mm": ProfileValid.H_B,
    "h_c_mm": ProfileValid.H_C,
    "h_r_l_mm": ProfileValid.H_R_L,
    "h_r_r_mm": ProfileValid.H_R_R,
    "h_r_mm": ProfileValid.H_R,
    "h_dr_mm": ProfileValid.H_DR,
}


@_register(0x03, "PROFILE", "PC2->PC1")
@dataclass(frozen=True)
class Profile(Message):
    """Material profile variables at the robot pose (A.31-A.41, Eq. 3.9), heights in mm.

    A variable whose bit is clear in ``valid_mask`` is unknown (its value is NaN); use
    :meth:`from_heights` to build the mask from the values.
    """

    frame: int = _wire("u32", "", "tracker frame counter of the POSE used")
    capture_time_us: int = _wire("u64", "us", "capture time of that frame, PC2 monotonic clock")
    h_a_mm: float = _wire("f32", "mm", "mean height across the blade width at x_a")
    h_b_mm: float = _wire("f32", "mm", "mean height under the blade at x_b")
    h_c_mm: float = _wire("f32", "mm", "mean height across the robot width at x_c")
    h_r_l_mm: float = _wire("f32", "mm", "mean height of the left ridge strip")
    h_r_r_mm: float = _wire("f32", "mm", "mean height of the right ridge strip")
    h_r_mm: float = _wire("f32", "mm", "(h_r_l + h_r_r) / 2")
    h_dr_mm: float = _wire("f32", "mm", "h_r - h_b")
    valid_mask: ProfileValid = _wire(
        "u8", "", "one bit per variable, set = known", enum=ProfileValid
    )

    @classmethod
    def from_heights(
        cls, frame: int, capture_time_us: int, **heights_mm: float | None
    ) -> Profile:
        """PROFILE from the known heights (keyword ``h_*_mm``); missing/None/NaN = unknown."""
        unknown = set(heights_mm) - set(_PROFILE_BITS)
        if unknown:
            raise TypeError(f"unknown profile variables: {sorted(unknown)}")
        mask = ProfileValid(0)
        vals = []
        for name, bit in _PROFILE_BITS.items():
            v = heights_mm.get(name)
            if v is None or math.isnan(v):
                vals.append(math.nan)
            else:
                vals.append(float(v))
                mask |= bit
        return cls(frame, capture_time_us, *vals, mask)

    def is_known(self, name: str) -> bool:
        """Whether variable ``name`` (e.g. ``"h_b_mm"``) is flagged known in ``valid_mask``."""
        return bool(self.valid_mask & _PROFILE_BITS[name])


@_register(0x04, "STEP_REQ", "PC2->PC1")
@dataclass(frozen=True)
class StepReq(Message):
    """Ask PC1 to move the scan stepper to an absolute position (answered by STEP_DONE)."""

    scan_id: int = _wire("u16", "", "scan this step belongs to")
    frame_index: int = _wire("u16", "", "index of the scan image to take after the step")
    target_position_usteps: int = _wire("i32", "usteps", "absolute target position")


@_register(0x05, "STEP_DONE", "PC1->PC2")
@dataclass(frozen=True)
class StepDone(Message):
    """PC1's acknowledgement of a STEP_REQ, sent when the stepper has settled (or failed)."""

    scan_id: int = _wire("u16", "", "scan_id of the request")
    frame_index: int = _wire("u16", "", "frame_index of the request")
    status: StepStatus = _wire(
        "u8", "", "0 OK, 1 DUPLICATE, 2 OUT_OF_SEQ, 3 FAULT", enum=StepStatus
    )
    actual_position_usteps: int = _wire("i32", "usteps", "position reached")


@_register(0x06, "SCAN_CTRL", "PC2->PC1")
@dataclass(frozen=True)
class ScanCtrl(Message):
    """Start, end or abort a scan; switch the laser."""

    scan_id: int = _wire("u16", "", "scan the command applies to")
    command: ScanCommand = _wire(
        "u8", "", "1 START, 2 END, 3 ABORT, 4 LASER_ON, 5 LASER_OFF", enum=ScanCommand
    )


@_register(0x07, "NACK", "both")
@dataclass(frozen=True)
class Nack(Message):
    """Refusal of a valid, received message (e.g. a STEP_REQ while not scanning)."""

    refused_msg_id: int = _wire("u8", "", "msg_id of the refused message")
    refused_seq: int = _wire("u16", "", "seq of the refused message")
    reason: NackReason = _wire("u8", "", "why it was refused", enum=NackReason)


# --------------------------------------------------------------------------------------------
# Field validation
# --------------------------------------------------------------------------------------------
#
# A frame whose CRC matches can still be wrong: a random corruption passes CRC-16 with
# probability 2**-16 once it is not one of the errors the CRC detects for certain (at most three
# flipped bits, or one burst of at most 16 bits, in the CRC-protected body). These checks reject
# values no sender of this protocol version can produce, at the cost of a few comparisons per
# frame. Every rule follows from the field documentation above: enum fields hold one of their
# members, flag fields only known bits, a LOST pose is all NaN and a tracked one finite, a
# PROFILE variable is finite exactly when its valid_mask bit is set. The checks see the raw
# values in field order (ints and floats as unpacked).

_isfinite = math.isfinite
_NODE_VALUES = frozenset(int(m) for m in Node)
_STATE_VALUES = frozenset(int(m) for m in RigState)
_STEP_STATUS_VALUES = frozenset(int(m) for m in StepStatus)
_SCAN_COMMAND_VALUES = frozenset(int(m) for m in ScanCommand)
_NACK_REASON_VALUES = frozenset(int(m) for m in NackReason)
_PROFILE_ALL_BITS = int(functools.reduce(operator.or_, ProfileValid))


def _index(cls: type[Message], name: str) -> int:
    return cls._NAMES.index(name)


def _make_heartbeat_check() -> Callable[[tuple[Any, ...]], str | None]:
    i_sender, i_state = _index(Heartbeat, "sender"), _index(Heartbeat, "state")
    i_pos = _index(Heartbeat, "stepper_position_usteps")
    i_last = _index(Heartbeat, "last_scan_frame")

    def check(v: tuple[Any, ...]) -> str | None:
        if v[i_sender] not in _NODE_VALUES:
            return "HEARTBEAT.sender is not a Node"
        if v[i_state] not in _STATE_VALUES:
            return "HEARTBEAT.state is not a RigState"
        if not -1 <= v[i_last] <= 0xFFFF:
            return "HEARTBEAT.last_scan_frame is neither -1 nor a frame index (0..65535)"
        if v[i_sender] == Node.PC2 and (v[i_pos] != 0 or v[i_last] != -1):
            return "a PC2 HEARTBEAT has stepper_position_usteps 0 and last_scan_frame -1"
        return None

    return check


def _make_pose_check() -> Callable[[tuple[Any, ...]], str | None]:
    i0 = _index(Pose, "x_c_mm")
    i1 = _index(Pose, "x_a_mm") + 1
    i_status = _index(Pose, "status")
    order = ("x_c_mm", "y_c_mm", "x_b_mm", "y_b_mm", "heading_deg", "v_b_mm_s", "x_a_mm")
    if Pose._NAMES[i0:i1] != order:
        raise AssertionError("POSE float fields moved: update _make_pose_check")
    lost, tracked, reacquired = (
        int(PoseStatus.LOST), int(PoseStatus.TRACKED), int(PoseStatus.REACQUIRED))
    inf, ninf = math.inf, -math.inf

    def check(v: tuple[Any, ...]) -> str | None:
        status = v[i_status]
        floats = v[i0:i1]
        if status == tracked or status == reacquired:
            x_c, y_c, x_b, y_b, heading, _v_b, x_a = floats
            if inf in floats or ninf in floats:
                return "a tracked POSE has no infinite value"
            # NaN != NaN; v_b may be NaN (no previous frame), the rest may not
            if x_c != x_c or y_c != y_c or x_b != x_b or y_b != y_b or x_a != x_a:
                return "a tracked POSE has finite positions"
            if not -180.0 <= heading <= 180.0:
                return "POSE.heading_deg is outside [-180, 180]"
            return None
        if status == lost:
            for x in floats:
                if x == x:
                    return "a LOST POSE has every float NaN"
            return None
        return "POSE.status is not a PoseStatus"

    return check


def _make_profile_check() -> Callable[[tuple[Any, ...]], str | None]:
    i_mask = _index(Profile, "valid_mask")
    idx = [_index(Profile, name) for name in _PROFILE_BITS]
    bits = [int(bit) for bit in _PROFILE_BITS.values()]
    i0, i1 = idx[0], idx[-1] + 1
    if idx != list(range(i0, i1)) or bits != [1 << k for k in range(len(bits))]:
        raise AssertionError("PROFILE fields moved: update _make_profile_check")
    inf, ninf = math.inf, -math.inf

    def check(v: tuple[Any, ...]) -> str | None:
        mask = v[i_mask]
        if mask & ~_PROFILE_ALL_BITS:
            return "PROFILE.valid_mask has bits that are not ProfileValid"
        h = v[i0:i1]
        if inf in h or ninf in h:
            return "PROFILE heights are finite or NaN"
        a, b, c, d, e, f, g = h
        unknown = ((a != a) | (b != b) << 1 | (c != c) << 2 | (d != d) << 3 | (e != e) << 4
                   | (f != f) << 5 | (g != g) << 6)
        if unknown != _PROFILE_ALL_BITS & ~mask:
            return "PROFILE.valid_mask disagrees with which heights are NaN (unknown)"
        return None

    return check


def _make_enum_check(
    cls: type[Message], name: str, values: frozenset[int], what: str
) -> Callable[[tuple[Any, ...]], str | None]:
    i = _index(cls, name)
    reason = f"{cls.NAME}.{name} is not a {what}"

    def check(v: tuple[Any, ...]) -> str | None:
        return None if v[i] in values else reason

    return check


def _make_nack_check() -> Callable[[tuple[Any, ...]], str | None]:
    i_id, i_reason = _index(Nack, "refused_msg_id"), _index(Nack, "reason")
    known_ids = frozenset(MESSAGES)

    def check(v: tuple[Any, ...]) -> str | None:
        if v[i_id] not in known_ids:
            return "NACK.refused_msg_id is not a message id"
        if v[i_reason] not in _NACK_REASON_VALUES:
            return "NACK.reason is not a NackReason"
        return None

    return check


Heartbeat._CHECK = staticmethod(_make_heartbeat_check())  # type: ignore[assignment]
Pose._CHECK = staticmethod(_make_pose_check())  # type: ignore[assignment]
Profile._CHECK = staticmethod(_make_profile_check())  # type: ignore[assignment]
StepDone._CHECK = staticmethod(  # type: ignore[assignment]
    _make_enum_check(StepDone, "status", _STEP_STATUS_VALUES, "StepStatus"))
ScanCtrl._CHECK = staticmethod(  # type: ignore[assignment]
    _make_enum_check(ScanCtrl, "command", _SCAN_COMMAND_VALUES, "ScanCommand"))
Nack._CHECK = staticmethod(_make_nack_check())  # type: ignore[assignment]
# STEP_REQ: every value is possible (PC1 checks the sequence of frame indices and its range).


def field_error(msg: Message) -> str | None:
    """Why ``msg``'s field values are impossible for this protocol version, or None if valid.

    The same rules reject received frames in a validating :class:`Decoder`; a sender should
    check with this before sending (the link does).
    """
    check = type(msg)._CHECK
    return None if check is None else check(msg._GET(msg))


# Message class (or None) for each possible first body byte: the decoder's id lookup.
_MESSAGES_BY_BYTE: tuple[type[Message] | None, ...] = tuple(MESSAGES.get(i) for i in range(256))

#: Longest frame body (msg_id + seq + payload + CRC) of all messages, bytes.
MAX_BODY_SIZE = max(HEADER_SIZE + c.PAYLOAD_SIZE + CRC_SIZE for c in MESSAGES.values())
#: Longest COBS-encoded frame without delimiters, bytes (the decoder's default bound).
MAX_ENCODED_SIZE = cobs_max_encoded_size(MAX_BODY_SIZE)


# --------------------------------------------------------------------------------------------
# Encoding
# --------------------------------------------------------------------------------------------


def _range_error(msg: Message, seq: int) -> ValueError:
    if not isinstance(seq, int) or not 0 <= seq <= _SEQ_MASK:
        return ValueError(f"seq must be an int in 0..65535, got {seq!r}")
    for fi in msg.FIELDS:
        v = getattr(msg, fi.name)
        _, _, _, lo, hi = _WIRE_TYPES[fi.wire_type]
        if fi.wire_type == "f32":
            ok = isinstance(v, int | float) and (
                math.isnan(v) or math.isinf(v) or abs(v) <= 3.4028234663852886e38
            )
        else:
            ok = isinstance(v, int) and lo <= v <= hi
        if not ok:
            return ValueError(f"{msg.NAME}.{fi.name} = {v!r} does not fit {fi.wire_type}")
    return ValueError(f"cannot pack {msg!r}")


def encode_payload(msg: Message) -> bytes:
    """Payload bytes of ``msg`` (raises ValueError if a field does not fit its wire type)."""
    try:
        return msg._PAYLOAD.pack(*msg._GET(msg))
    except (struct.error, OverflowError, TypeError) as e:
        raise _range_error(msg, 0) from e


def encode(msg: Message, seq: int) -> bytes:
    """The wire frame of ``msg`` with sequence number ``seq`` (0..65535), delimiters included."""
    cls = type(msg)
    try:
        body = cls._BODY.pack(cls.MSG_ID, seq, *cls._GET(msg))
    except (struct.error, OverflowError, TypeError) as e:
        raise _range_error(msg, seq) from e
    crc = crc16_mcrf4xx(body + cls._SCHEMA_BYTES)
    return b"\x00" + cobs_encode(body + crc.to_bytes(2, "little")) + b"\x00"


def encode_raw(msg_id: int, seq: int, payload: bytes, *, schema: int | None = None) -> bytes:
    """Wire frame from raw parts (tests, tools, simulating a peer with another layout).

    ``schema`` defaults to the registered schema byte of ``msg_id`` (0 for an unknown id).
    No length check is made.
    """
    if schema is None:
        cls = MESSAGES.get(msg_id)
        schema = cls.SCHEMA if cls is not None else 0
    body = struct.pack("<BH", msg_id, seq) + bytes(payload)
    crc = crc16_mcrf4xx(body + bytes([schema]))
    return b"\x00" + cobs_encode(body + crc.to_bytes(2, "little")) + b"\x00"


class Encoder:
    """Encoder keeping one sequence counter per message id (starting at ``first_seq``)."""

    def __init__(self, first_seq: int = 0) -> None:
        self._first = first_seq & _SEQ_MASK
        self._next: dict[int, int] = {}

    def encode(self, msg: Message) -> bytes:
        """Wire frame of ``msg`` with the next sequence number of its message id."""
        seq = self._next.get(msg.MSG_ID, self._first)
        frame = encode(msg, seq)
        self._next[msg.MSG_ID] = (seq + 1) & _SEQ_MASK
        return frame

    def next_seq(self, msg_cls: type[Message]) -> int:
        """The sequence number the next message of ``msg_cls`` will get."""
        return self._next.get(msg_cls.MSG_ID, self._first)


# --------------------------------------------------------------------------------------------
# Decoding
# --------------------------------------------------------------------------------------------


class Frame(NamedTuple):
    """A received message with its sequence number."""

    msg: Message
    seq: int


_tuple_new = tuple.__new__


def decode(frame: bytes | bytearray, *, validate: bool = False) -> Frame:
    """Decode exactly one wire frame (delimiters optional). Raises a :class:`ProtocolError`.

    With ``validate``, a frame whose fields are impossible raises :class:`FieldError`.
    """
    chunk = bytes(frame).strip(b"\x00")
    if b"\x00" in chunk:
        raise CobsError("0x00 inside a frame")
    if not chunk:
        raise LengthError("empty frame")
    dec = Decoder(validate=validate)
    dec._discarding = False
    out = dec.feed_frames(chunk + b"\x00")
    if out:
        return out[0]
    st = dec.stats()
    if st.cobs_errors:
        raise CobsError("invalid COBS encoding")
    if st.unknown_ids:
        raise UnknownIdError("unknown message id")
    if st.crc_errors:
        raise CrcError("CRC mismatch (corrupted, or the peer uses another message layout)")
    if st.invalid_fields:
        body = cobs_decode(chunk)
        cls = MESSAGES[body[0]]
        check = cls._CHECK
        reason = check(cls._PAYLOAD.unpack_from(body, HEADER_SIZE)) if check else None
        raise FieldError(reason or "impossible field values")
    raise LengthError("wrong frame length for the message id")


@dataclass(frozen=True)
class DecoderStats:
    """Snapshot of a :class:`Decoder`'s counters.

    Every non-delimiter byte received is, once its frame ends, either part of an accepted frame
    or counted in ``bytes_discarded``.
    """

    frames_ok: int = 0  #: frames accepted
    crc_errors: int = 0  #: CRC mismatch (corruption, or a peer with another layout)
    length_errors: int = 0  #: wrong length for the message id, or longer than any frame
    unknown_ids: int = 0  #: message id not in this protocol version
    cobs_errors: int = 0  #: invalid COBS code bytes
    seq_gaps: int = 0  #: missing sequence numbers (per message id; a gap of k adds k)
    seq_resets: int = 0  #: repeated or backwards sequence numbers (e.g. peer restarted)
    bytes_discarded: int = 0  #: bytes of rejected frames and of garbage before the first 0x00
    invalid_fields: int = 0  #: CRC matched but the fields are impossible (validating decoder)

    @property
    def frame_errors(self) -> int:
        """All rejected frames: crc + length + unknown id + COBS + invalid-field errors."""
        return (self.crc_errors + self.length_errors + self.unknown_ids + self.cobs_errors
                + self.invalid_fields)


class Decoder:
    """Incremental frame decoder: feed it bytes in any chunking, get messages back.

    Bytes before the first 0x00 are discarded (the stream may start mid-frame). After any
    garbage the decoder resynchronises at the next 0x00. At most ``max_frame_size`` bytes
    (default :data:`MAX_ENCODED_SIZE`) of an unfinished frame are kept: a longer run without a
    0x00 is counted once as a length error and discarded up to the next 0x00.

    With ``validate``, a frame that passes the CRC but whose field values are impossible
    (:func:`field_error`) is rejected too and counted in ``invalid_fields``; its sequence number
    is ignored. Without it (the default) unknown enum values are delivered as plain ints.
    """

    def __init__(self, max_frame_size: int = MAX_ENCODED_SIZE, *, validate: bool = False) -> None:
        if max_frame_size < MAX_ENCODED_SIZE:
            raise ValueError(f"max_frame_size must be >= {MAX_ENCODED_SIZE}")
        self._max = max_frame_size
        self.validate = validate
        self.reset()

    def reset(self) -> None:
        """Forget the partial frame, the sequence numbers and the counters."""
        self._pending = b""
        self._discarding = True  # until the first 0x00
        self._last_seq: dict[int, int] = {}
        self._ok = self._crc = self._length = self._unknown = self._cobs = 0
        self._gaps = self._resets = self._discarded = self._invalid = 0

    def stats(self) -> DecoderStats:
        """Frozen snapshot of the counters."""
        return DecoderStats(
            self._ok, self._crc, self._length, self._unknown, self._cobs,
            self._gaps, self._resets, self._discarded, self._invalid,
        )

    def last_seq(self, msg_cls: type[Message]) -> int | None:
        """Sequence number of the last accepted frame of ``msg_cls`` (None if none yet)."""
        return self._last_seq.get(msg_cls.MSG_ID)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Message]:
        """Consume ``data``; return the messages of the frames it completes, in order."""
        return [f.msg for f in self.feed_frames(data)]

    def feed_frames(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Like :meth:`feed`, returning :class:`Frame` (message and sequence number)."""
        out: list[Frame] = []
        data = bytes(data)
        if not data:
            return out
        if data.find(b"\x00") < 0:
            if self._discarding:
                self._discarded += len(data)
            else:
                self._pending += data
                if len(self._pending) > self._max:
                    self._overrun(self._pending)
            return out
        parts = data.split(b"\x00")
        first = parts[0]
        if self._discarding:
            self._discarded += len(first)
            self._discarding = False
        else:
            chunk = self._pending + first if self._pending else first
            if chunk:
                self._process(chunk, out)
        self._pending = b""
        process = self._process
        for chunk in parts[1:-1]:
            if chunk:
                process(chunk, out)
        tail = parts[-1]
        if len(tail) > self._max:
            self._overrun(tail)
        else:
            self._pending = tail
        return out

    def _overrun(self, data: bytes) -> None:
        self._length += 1
        self._discarded += len(data)
        self._pending = b""
        self._discarding = True

    def _process(self, chunk: bytes, out: list[Frame]) -> None:
        """Decode one non-empty, 0x00-free chunk; append its Frame or count its error."""
        n = len(chunk)
        if n > self._max:
            self._length += 1
            self._discarded += n
            return
        body = chunk[1:] if chunk[0] == n else _cobs_decode(chunk)
        if body is None:
            self._cobs += 1
            self._discarded += n
            return
        cls = _MESSAGES_BY_BYTE[body[0]] if body else None
        if cls is None:
            if body:
                self._unknown += 1
            else:
                self._length += 1
            self._discarded += n
            return
        if len(body) != cls._BODY_SIZE:
            self._length += 1
            self._discarded += n
            return
        # CRC over msg_id..payload, schema byte, then the received CRC: residue 0 if it matches.
        # (crc_hqx on bit-reflected bytes is CRC-16/MCRF4XX with its register bit-reflected.)
        if crc_hqx((body[:-2] + cls._SCHEMA_BYTES + body[-2:]).translate(_REV8), 0xFFFF):
            self._crc += 1
            self._discarded += n
            return
        values = cls._PAYLOAD.unpack_from(body, HEADER_SIZE)
        if self.validate:
            check = cls._CHECK
            if check is not None and check(values) is not None:
                self._invalid += 1
                self._discarded += n
                return
        self._ok += 1
        seq = body[1] | (body[2] << 8)
        mid = body[0]
        last = self._last_seq.get(mid)
        if last is not None:
            d = (seq - last - 1) & _SEQ_MASK
            if d:
                if d < _SEQ_HALF:
                    self._gaps += d
                else:
                    self._resets += 1
        self._last_seq[mid] = seq
        msg = cls._from_values(values)
        out.append(_tuple_new(Frame, (msg, seq)))  # = Frame(msg, seq), faster


# --------------------------------------------------------------------------------------------
# Sizes and rates
# --------------------------------------------------------------------------------------------


def frame_size(msg_cls: type[Message]) -> int:
    """Worst-case bytes on the wire for one frame of ``msg_cls``: COBS body + two delimiters."""
    return cobs_max_encoded_size(HEADER_SIZE + msg_cls.PAYLOAD_SIZE + CRC_SIZE) + 2


def max_rate_hz(msg_cls: type[Message], baud: int = BAUD) -> float:
    """Most frames of ``msg_cls`` per second a link of ``baud`` bit/s (8N1) can carry, Hz."""
    return baud / BITS_PER_BYTE_8N1 / frame_size(msg_cls)


@dataclass(frozen=True)
class MessageInfo:
    """One row of :func:`message_table`."""

    msg_id: int
    name: str
    cls: type[Message]
    direction: str
    schema: int  #: schema byte
    payload_size: int  #: bytes
    body_size: int  #: msg_id + seq + payload + CRC, bytes
    frame_size: int  #: worst case on the wire incl. COBS overhead and both delimiters, bytes
    max_rate_hz: float  #: frames/s at the given baud rate, 8N1
    fields: tuple[FieldInfo, ...]


def message_table(baud: int = BAUD) -> list[MessageInfo]:
    """Layout, sizes and maximum rate of every message, by id."""
    return [
        MessageInfo(
            c.MSG_ID, c.NAME, c, c.DIRECTION, c.SCHEMA, c.PAYLOAD_SIZE,
            HEADER_SIZE + c.PAYLOAD_SIZE + CRC_SIZE, frame_size(c), max_rate_hz(c, baud),
            c.FIELDS,
        )
        for _, c in sorted(MESSAGES.items())
    ]


def _check_registry(messages: Mapping[int, type[Message]]) -> None:
    for mid, cls in messages.items():
        if HEADER_SIZE + cls.PAYLOAD_SIZE + CRC_SIZE >= 254:
            raise AssertionError(f"{cls.NAME}: frames must stay below 254 bytes (one COBS block)")
        if mid != cls.MSG_ID:
            raise AssertionError(cls.NAME)


_check_registry(MESSAGES)
