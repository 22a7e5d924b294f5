"""Serial protocol between PC2 (this package, the vision computer) and PC1 (real-time control, C).

The link is a 115200-baud 8N1 serial line. This module is pure: it turns message objects into
bytes and bytes into message objects, and counts what it rejects. It does no I/O.

Wire format (protocol version 2)
--------------------------------
One frame on the wire is::

    0x00 | COBS( msg_id u8 | seq u16 | payload | crc32 ) | 0x00

* Integers and floats are little-endian and packed (no padding). Each message id has a FIXED
  payload length; a frame of another length is rejected.
* ``seq`` is a per-message-id counter kept by the sender, incremented by one (mod 2**16) for each
  frame of that id it sends. The receiver counts missing numbers (``seq_gaps``) and backwards
  jumps or repeats (``seq_resets``, e.g. after a peer restart).
* ``crc32`` is CRC-32C (Castagnoli: polynomial 0x1EDC6F41, reflected 0x82F63B78, init
  0xFFFFFFFF, final XOR 0xFFFFFFFF, check value 0xE3069283 for ``b"123456789"``) over the
  message's *schema byte* followed by msg_id, seq and payload (MAVLink's CRC_EXTRA idea, with
  the extra byte first). The schema byte is not sent; it is derived from the message's name and
  its fields' names and C types (see :func:`schema_byte`), so a peer built with another layout
  of a message is rejected as a CRC error rather than misread.
* COBS (Consistent Overhead Byte Stuffing) removes every 0x00 from the frame body, so 0x00 only
  ever delimits frames: a receiver resynchronises at the next 0x00 after any garbage. Frames
  here are shorter than 254 bytes, so COBS adds exactly one byte. Each frame is sent with a
  delimiter on both sides, so losing or corrupting one delimiter costs at most one frame.

Integrity: CRC-32C has Hamming distance 6 at these frame lengths (every error of at most five
flipped bits in the CRC-protected body is detected) and detects every burst of at most 32 bits;
anything else passes it with probability 2**-32. A corrupted COBS code byte moves bytes around;
such frames are rejected by the COBS structure or the fixed length in most cases and otherwise
by the CRC. A validating :class:`Decoder` (``validate=True``, as the link uses it) also rejects
frames whose field values no sender of this version produces (:func:`field_error`; the rules
are :data:`FIELD_RULES`). ``benchmarks/bench_protocol.py`` measures both by class.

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
from collections.abc import Callable, Iterable, Mapping
from dataclasses import MISSING, dataclass, field
from dataclasses import fields as dataclass_fields
from enum import IntEnum, IntFlag
from typing import Any, ClassVar, NamedTuple, Self

from crc32c import crc32c as _crc32c

__all__ = [
    "BAUD",
    "BITS_PER_BYTE_8N1",
    "CRC32C_CHECK",
    "CRC32C_RESIDUE",
    "CRC32C_TABLE",
    "CRC_SIZE",
    "FIELD_RULES",
    "HEADER_SIZE",
    "HEARTBEAT_HZ",
    "LINK_LOST_S",
    "PROFILE_PAST_EDGE_SHIFT",
    "PROFILE_SPARSE_SHIFT",
    "PROFILE_VARIABLES",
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
    "HeightStatus",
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
    "ScanMode",
    "StepDone",
    "StepReq",
    "StepStatus",
    "UnknownIdError",
    "cobs_decode",
    "cobs_encode",
    "cobs_max_encoded_size",
    "crc32c",
    "crc32c_table",
    "decode",
    "encode",
    "encode_payload",
    "encode_raw",
    "field_error",
    "frame_crc",
    "frame_size",
    "max_rate_hz",
    "message_table",
    "schema_byte",
]

#: Version of this protocol, sent in every HEARTBEAT (1: CRC-16 frames; 2: CRC-32C frames,
#: POSE target heights, PROFILE reasons, SCAN_CTRL hardware-trigger mode).
PROTOCOL_VERSION = 2
#: Default line speed of the PC1-PC2 serial link, bit/s.
BAUD = 115200
#: Bits per byte on an 8N1 line (start bit + 8 data bits + stop bit).
BITS_PER_BYTE_8N1 = 10
#: msg_id u8 + seq u16, bytes.
HEADER_SIZE = 3
#: The trailing CRC-32C, bytes.
CRC_SIZE = 4
#: Frame delimiter byte.
DELIMITER = 0x00
#: CRC-32C of the ASCII bytes ``123456789`` (the standard check value).
CRC32C_CHECK = 0xE3069283
#: CRC-32C of any byte string followed by its own CRC-32C (little-endian): the receiver's test.
CRC32C_RESIDUE = 0x48674BC7
#: Each side's HEARTBEAT rate, Hz: a heartbeat at least every 1 / HEARTBEAT_HZ s (200 ms).
HEARTBEAT_HZ = 5.0
#: Default time without a valid heartbeat after which a side counts the other as lost, s (three
#: heartbeat periods; PC2's is the rig's ``[serial] pc1_lost_after``).
LINK_LOST_S = 0.6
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
    REACQUIRED = 1  #: both targets found again after a loss, or the first time (v_b restarts)
    LOST = 2  #: targets not found; every float of the POSE is NaN


class HeightStatus(IntEnum):
    """Where a POSE's target heights (``z_c_mm``, ``z_b_mm``) and ``pitch_deg`` come from."""

    UNKNOWN = 0  #: not given: the two heights and the pitch are NaN
    ASSUMED = 1  #: the rig's configured target heights (the pitch they imply)
    MEASURED = 2  #: measured in this frame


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


class ScanMode(IntEnum):
    """How a scan's frames are stepped and triggered (SCAN_CTRL START)."""

    STEPPED = 0  #: PC2 asks for every step with a STEP_REQ and triggers the camera itself
    HW_TRIGGER = 1  #: PC1 steps through the schedule and triggers the camera by its line


class NackReason(IntEnum):
    """Why a message was refused, in NACK."""

    BAD_STATE = 1  #: not allowed in the receiver's current state
    OUT_OF_RANGE = 2  #: a field value is outside the allowed range
    BUSY = 3  #: the receiver is still executing a previous request
    UNSUPPORTED = 4  #: valid frame, but the receiver does not handle this message/value


class ProfileValid(IntFlag):
    """Bits of PROFILE.valid_mask: per variable, known, or why it is unknown (at most one of the
    three bits of a variable is set; none set: unknown, no height map to take it from).

    Bits 0-6: the variable is known (its value is a number; otherwise it is NaN). Bits 8-14: it
    is unknown because too little of its area has a height. Bits 16-22: it is unknown because its
    area lies past the removal edge. Bit ``k``, ``k + 8`` and ``k + 16`` belong to the ``k``-th
    height of the PROFILE (``h_a_mm`` = 0 ... ``h_dr_mm`` = 6).
    """

    H_A = 1 << 0
    H_B = 1 << 1
    H_C = 1 << 2
    H_R_L = 1 << 3
    H_R_R = 1 << 4
    H_R = 1 << 5
    H_DR = 1 << 6
    H_A_SPARSE = 1 << 8
    H_B_SPARSE = 1 << 9
    H_C_SPARSE = 1 << 10
    H_R_L_SPARSE = 1 << 11
    H_R_R_SPARSE = 1 << 12
    H_R_SPARSE = 1 << 13
    H_DR_SPARSE = 1 << 14
    H_A_PAST_EDGE = 1 << 16
    H_B_PAST_EDGE = 1 << 17
    H_C_PAST_EDGE = 1 << 18
    H_R_L_PAST_EDGE = 1 << 19
    H_R_R_PAST_EDGE = 1 << 20
    H_R_PAST_EDGE = 1 << 21
    H_DR_PAST_EDGE = 1 << 22


#: Shift of ProfileValid's group of "too little known area" bits, and of "past the removal edge".
PROFILE_SPARSE_SHIFT = 8
PROFILE_PAST_EDGE_SHIFT = 16


# --------------------------------------------------------------------------------------------
# CRC-32C and COBS
# --------------------------------------------------------------------------------------------


def _make_crc32c_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        table.append(c)
    return tuple(table)


#: 256-entry table of the reflected CRC-32C (the C header's, and :func:`crc32c_table`'s).
CRC32C_TABLE = _make_crc32c_table()


def crc32c(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-32C (Castagnoli) of ``data``, continuing from the finished CRC ``crc`` (0 to start).

    Init 0xFFFFFFFF, reflected, final XOR 0xFFFFFFFF: ``crc32c(b"123456789") == 0xE3069283``
    and ``crc32c(b + c) == crc32c(c, crc32c(b))``. Computed by the ``crc32c`` package (SSE4.2
    or ARMv8 CRC instructions where the CPU has them); :func:`crc32c_table` is the textbook
    table-driven loop it is tested against (and the C header's).
    """
    return _crc32c(data, crc)


def crc32c_table(data: bytes | bytearray, crc: int = 0) -> int:
    """Reference CRC-32C: byte-wise loop over the 256-entry :data:`CRC32C_TABLE`."""
    table = CRC32C_TABLE
    c = crc ^ 0xFFFF_FFFF
    for b in data:
        c = (c >> 8) ^ table[(c ^ b) & 0xFF]
    return c ^ 0xFFFF_FFFF


def frame_crc(schema: int, body: bytes | bytearray) -> int:
    """The CRC of a frame: CRC-32C over the schema byte, then ``body`` (msg_id, seq, payload)."""
    return _crc32c(body, _crc32c(bytes([schema])))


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
    accept: str = "",
    default: Any = MISSING,
) -> Any:
    """A dataclass field with its wire type, unit, meaning and accepted values as metadata.

    ``accept``: the values a receiver accepts, in words, when not every value of the wire type
    (enum fields: their members, written out by the documentation; "" otherwise: any value).
    """
    if wire_type not in _WIRE_TYPES:
        raise ValueError(f"unknown wire type {wire_type!r}")
    md = {"wire": wire_type, "unit": unit, "doc": doc, "enum": enum, "accept": accept}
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
    accept: str = ""  #: the values a receiver accepts, in words ("": see ``enum``, or any)


def schema_byte(name: str, layout: Iterable[tuple[str, str]]) -> int:
    """Schema byte of a message: its name and ``(field name, wire type)`` layout, folded to 8 bits.

    The ASCII text ``"NAME ctype1 name1 ctype2 name2 ... "`` (C type names, single spaces,
    trailing space) is run through CRC-32C and folded to one byte by XOR of its four bytes.
    Renaming, retyping, reordering, adding or removing a field changes it (with probability
    255/256).
    """
    text = name + " " + "".join(f"{_WIRE_TYPES[t][1]} {n} " for n, t in layout)
    crc = _crc32c(text.encode("ascii"))
    return (crc ^ (crc >> 8) ^ (crc >> 16) ^ (crc >> 24)) & 0xFF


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
    _CRC_INIT: ClassVar[int]  # CRC-32C of the schema byte: where the frame's CRC starts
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


class _FlagTable(dict):  # type: ignore[type-arg]
    """Decoded value of a wider flag field: ``table[v]`` is ``flag(v)``, remembered (up to a
    bound: garbage that passed a non-validating decoder must not grow it forever)."""

    def __init__(self, flag: type[IntFlag]) -> None:
        super().__init__()
        self.flag = flag

    def __missing__(self, v: int) -> IntFlag:
        member = self.flag(v)
        if len(self) < 4096:
            self[v] = member
        return member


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
                    enum.__name__ if enum else None, f.metadata["accept"],
                )
            )
            if enum is not None:
                if wt == "u8":
                    convert.append((f.name, _enum_table(enum)))
                elif issubclass(enum, IntFlag) and wt in ("u16", "u32"):
                    convert.append((f.name, _FlagTable(enum)))
                else:
                    raise TypeError(f"{name}.{f.name}: enum fields are u8 (flags u8-u32)")
            codes += code
            offset += size
        cls.MSG_ID = msg_id
        cls.NAME = name
        cls.DIRECTION = direction
        cls.FIELDS = tuple(infos)
        cls.PAYLOAD_SIZE = offset
        cls.SCHEMA = schema_byte(name, ((fi.name, fi.wire_type) for fi in infos))
        cls._CRC_INIT = _crc32c(bytes([cls.SCHEMA]))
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
    """Liveness and link health, sent by both computers at 5 Hz (at least every 200 ms).

    The ``rx_*`` counters are the sender's receive statistics for frames from the other side,
    modulo 2**32. PC2 sends ``stepper_position_usteps = 0`` and ``last_scan_frame = -1``. The
    HEARTBEAT's layout is the same in every protocol version from 2 on, so that a receiver can
    always read the peer's ``protocol_version``.
    """

    protocol_version: int = _wire(
        "u8", "", "PROTOCOL_VERSION of the sender",
        accept=f"any; not {PROTOCOL_VERSION}: see [protocol version](#protocol-version)")
    sender: Node = _wire("u8", "", "who sends", enum=Node)
    state: RigState = _wire("u8", "", "state of the sender", enum=RigState)
    uptime_ms: int = _wire("u32", "ms", "time since the sender started, mod 2**32")
    rx_crc_errors: int = _wire("u32", "", "frames received with a bad CRC, mod 2**32")
    rx_seq_gaps: int = _wire("u32", "", "missing sequence numbers received, mod 2**32")
    rx_frames_ok: int = _wire("u32", "", "valid frames received, mod 2**32")
    stepper_position_usteps: int = _wire(
        "i32", "usteps", "PC1: stepper position; PC2: 0", accept="PC2: 0", default=0
    )
    last_scan_frame: int = _wire(
        "i32", "", "PC1: frame_index of the last completed step or trigger, -1 = none; PC2: -1",
        accept="-1 or 0..65535; PC2: -1", default=-1,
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


_TRACKED_ONLY = "finite if status is 0 or 1; NaN if 2"


@_register(0x02, "POSE", "PC2->PC1")
@dataclass(frozen=True)
class Pose(Message):
    """Robot pose from the tracking camera, one per tracker frame (world frame, mm).

    PC1 gets the capture time in its own clock as (receive time - ``age_us``), so the two clocks
    need not be synchronised. For ``status == LOST`` every float is NaN (see :meth:`lost`).
    ``z_c_mm``, ``z_b_mm`` (the targets' heights above the floor, world Z) and ``pitch_deg``
    (the robot's pitch they imply) are NaN with ``height_status`` UNKNOWN until the tracker
    fills them in.
    """

    capture_time_us: int = _wire("u64", "us", "capture time of the image, PC2 monotonic clock")
    age_us: int = _wire("u32", "us", "time from capture to sending")
    frame: int = _wire("u32", "", "tracker frame counter")
    x_c_mm: float = _wire("f32", "mm", "robot centre (large target) X", accept=_TRACKED_ONLY)
    y_c_mm: float = _wire("f32", "mm", "robot centre (large target) Y", accept=_TRACKED_ONLY)
    x_b_mm: float = _wire("f32", "mm", "blade edge (small target) X", accept=_TRACKED_ONLY)
    y_b_mm: float = _wire("f32", "mm", "blade edge (small target) Y", accept=_TRACKED_ONLY)
    heading_deg: float = _wire(
        "f32", "deg", "atan2(y_b - y_c, x_b - x_c) (A.17), from +X towards +Y",
        accept="-180..180 if status is 0 or 1 (-180 and 180: the same direction); NaN if 2")
    v_b_mm_s: float = _wire(
        "f32", "mm/s", "velocity of x_b, backward difference",
        accept="finite or NaN if status is 0 or 1 (NaN: no previous frame to difference "
               "with, as on every REACQUIRED frame after a loss and the first); NaN if 2")
    x_a_mm: float = _wire("f32", "mm", "x_b + delta_a along the heading", accept=_TRACKED_ONLY)
    status: PoseStatus = _wire("u8", "", "how the pose was found", enum=PoseStatus)
    z_c_mm: float = _wire(
        "f32", "mm", "height of the large target above the floor",
        accept="finite if height_status is 1 or 2; NaN if 0", default=math.nan)
    z_b_mm: float = _wire(
        "f32", "mm", "height of the small target above the floor",
        accept="finite if height_status is 1 or 2; NaN if 0", default=math.nan)
    pitch_deg: float = _wire(
        "f32", "deg", "atan2(z_b - z_c, horizontal distance c->b): positive = blade end up",
        accept="-90..90 if height_status is 1 or 2; NaN if 0", default=math.nan)
    height_status: HeightStatus = _wire(
        "u8", "", "where z_c_mm, z_b_mm and pitch_deg come from", enum=HeightStatus,
        accept="0 UNKNOWN if status is 2", default=HeightStatus.UNKNOWN)

    @classmethod
    def lost(cls, capture_time_us: int, age_us: int, frame: int) -> Pose:
        """A POSE with status LOST and every float NaN."""
        nan = math.nan
        return cls(capture_time_us, age_us, frame, nan, nan, nan, nan, nan, nan, nan,
                   PoseStatus.LOST)


#: The PROFILE's heights in field order; the k-th owns ProfileValid bits k, k + 8 and k + 16.
PROFILE_VARIABLES = ("h_a_mm", "h_b_mm", "h_c_mm", "h_r_l_mm", "h_r_r_mm", "h_r_mm", "h_dr_mm")
_PROFILE_BITS = {name: ProfileValid(1 << k) for k, name in enumerate(PROFILE_VARIABLES)}
_PROFILE_HEIGHT = "finite if its known bit (ProfileValid) is set, else NaN"


@_register(0x03, "PROFILE", "PC2->PC1")
@dataclass(frozen=True)
class Profile(Message):
    """Material profile variables at the robot pose (A.31-A.41, Eq. 3.9), heights in mm.

    A variable whose known bit is clear in ``valid_mask`` is unknown (its value is NaN), and
    its other two bits may say why; use :meth:`from_heights` to build the mask from the values.
    """

    frame: int = _wire("u32", "", "tracker frame counter of the POSE used")
    capture_time_us: int = _wire("u64", "us", "capture time of that frame, PC2 monotonic clock")
    h_a_mm: float = _wire("f32", "mm", "mean height across the blade width at x_a",
                          accept=_PROFILE_HEIGHT)
    h_b_mm: float = _wire("f32", "mm", "mean height under the blade at x_b",
                          accept=_PROFILE_HEIGHT)
    h_c_mm: float = _wire("f32", "mm", "mean height across the robot width at x_c",
                          accept=_PROFILE_HEIGHT)
    h_r_l_mm: float = _wire("f32", "mm", "mean height of the left ridge strip",
                            accept=_PROFILE_HEIGHT)
    h_r_r_mm: float = _wire("f32", "mm", "mean height of the right ridge strip",
                            accept=_PROFILE_HEIGHT)
    h_r_mm: float = _wire("f32", "mm", "(h_r_l + h_r_r) / 2", accept=_PROFILE_HEIGHT)
    h_dr_mm: float = _wire("f32", "mm", "h_r - h_b", accept=_PROFILE_HEIGHT)
    valid_mask: ProfileValid = _wire(
        "u32", "", "per variable: known, too little known area, or past the removal edge",
        enum=ProfileValid,
        accept="ProfileValid bits only; at most one of the three bits of a variable")

    @classmethod
    def from_heights(
        cls, frame: int, capture_time_us: int, *, sparse: Iterable[str] = (),
        past_edge: Iterable[str] = (), **heights_mm: float | None,
    ) -> Profile:
        """PROFILE from the known heights (keyword ``h_*_mm``); missing/None/NaN = unknown.

        ``sparse``: names of unknown variables whose area has too little known height;
        ``past_edge``: of unknown variables whose area lies past the removal edge.
        """
        sparse, past_edge = set(sparse), set(past_edge)
        unknown = (set(heights_mm) | sparse | past_edge) - set(_PROFILE_BITS)
        if unknown:
            raise TypeError(f"unknown profile variables: {sorted(unknown)}")
        mask = ProfileValid(0)
        vals = []
        for name, bit in _PROFILE_BITS.items():
            v = heights_mm.get(name)
            known = v is not None and not math.isnan(v)
            if known and (name in sparse or name in past_edge):
                raise ValueError(f"{name} is known: it cannot be sparse or past the edge too")
            if name in sparse and name in past_edge:
                raise ValueError(f"{name}: sparse or past the edge, not both")
            vals.append(float(v) if known else math.nan)  # type: ignore[arg-type]
            if known:
                mask |= bit
            elif name in sparse:
                mask |= ProfileValid(bit << PROFILE_SPARSE_SHIFT)
            elif name in past_edge:
                mask |= ProfileValid(bit << PROFILE_PAST_EDGE_SHIFT)
        return cls(frame, capture_time_us, *vals, mask)

    def is_known(self, name: str) -> bool:
        """Whether variable ``name`` (e.g. ``"h_b_mm"``) is flagged known in ``valid_mask``."""
        return bool(self.valid_mask & _PROFILE_BITS[name])

    def variable_state(self, name: str) -> str:
        """``"known"``, ``"sparse"`` (too little known area), ``"past_edge"`` or ``"unknown"``."""
        bit, mask = int(_PROFILE_BITS[name]), int(self.valid_mask)
        if mask & bit:
            return "known"
        if mask & (bit << PROFILE_SPARSE_SHIFT):
            return "sparse"
        if mask & (bit << PROFILE_PAST_EDGE_SHIFT):
            return "past_edge"
        return "unknown"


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
    """PC1's answer to a STEP_REQ once the stepper has settled, or a HW_TRIGGER frame's report.

    In a HW_TRIGGER scan PC1 sends one, status OK, for each frame it triggers.
    """

    scan_id: int = _wire("u16", "", "scan_id of the request (or of the HW_TRIGGER scan)")
    frame_index: int = _wire("u16", "", "frame_index of the request (or of the frame triggered)")
    status: StepStatus = _wire("u8", "", "PC1's answer", enum=StepStatus)
    actual_position_usteps: int = _wire("i32", "usteps", "position reached")


_START_HW = "START with mode HW_TRIGGER: "
_ELSE_0 = "; else 0"


@_register(0x06, "SCAN_CTRL", "PC2->PC1")
@dataclass(frozen=True)
class ScanCtrl(Message):
    """Start, end or abort a scan; switch the laser. A START says how the scan is stepped.

    ``mode`` and the schedule (``start_position_usteps`` ... ``exposure_us``) are used by START
    only and are 0 in every other command and in a STEPPED START. In a HW_TRIGGER scan PC1 takes
    ``dark_frames`` laser-off frames at the start position, then ``frames`` laser-on frames:
    the first at the start position, each next one ``coarse_step_usteps`` further for the first
    ``coarse_frames`` frames, ``fine_step_usteps`` after that.
    """

    scan_id: int = _wire("u16", "", "scan the command applies to")
    command: ScanCommand = _wire("u8", "", "what to do", enum=ScanCommand)
    mode: ScanMode = _wire("u8", "", "START: how the scan is stepped", enum=ScanMode,
                           accept="0 STEPPED unless command is 1 START", default=ScanMode.STEPPED)
    start_position_usteps: int = _wire(
        "i32", "usteps", "HW_TRIGGER: absolute stepper position of the first frames",
        accept=_START_HW + "any" + _ELSE_0, default=0)
    dark_frames: int = _wire(
        "u8", "", "HW_TRIGGER: laser-off frames first, at the start position",
        accept=_START_HW + "any" + _ELSE_0, default=0)
    frames: int = _wire("u16", "", "HW_TRIGGER: laser-on frames",
                        accept=_START_HW + ">= 1" + _ELSE_0, default=0)
    coarse_frames: int = _wire(
        "u16", "", "HW_TRIGGER: laser-on frames followed by a coarse step",
        accept=_START_HW + "0..frames" + _ELSE_0, default=0)
    coarse_step_usteps: int = _wire(
        "u8", "usteps", "HW_TRIGGER: step after each of the first coarse_frames frames",
        accept=_START_HW + ">= 1" + _ELSE_0, default=0)
    fine_step_usteps: int = _wire(
        "u8", "usteps", "HW_TRIGGER: step after each later frame",
        accept=_START_HW + ">= 1" + _ELSE_0, default=0)
    frame_period_ms: int = _wire(
        "u16", "ms", "HW_TRIGGER: shortest time from one trigger to the next",
        accept=_START_HW + ">= 1" + _ELSE_0, default=0)
    exposure_us: int = _wire(
        "u32", "us", "HW_TRIGGER: the camera's exposure; the stepper holds still for it",
        accept=_START_HW + "1 .. 1000 x frame_period_ms - 1" + _ELSE_0, default=0)

    @classmethod
    def hw_trigger_start(
        cls, scan_id: int, *, start_position_usteps: int, frames: int, coarse_frames: int,
        coarse_step_usteps: int, fine_step_usteps: int, frame_period_ms: int, exposure_us: int,
        dark_frames: int = 1,
    ) -> ScanCtrl:
        """The SCAN_CTRL START of a hardware-triggered scan (see the class docstring)."""
        return cls(scan_id, ScanCommand.START, ScanMode.HW_TRIGGER, start_position_usteps,
                   dark_frames, frames, coarse_frames, coarse_step_usteps, fine_step_usteps,
                   frame_period_ms, exposure_us)

    def frame_positions(self) -> tuple[int, ...]:
        """HW_TRIGGER: the stepper position of every frame, dark frames first, usteps."""
        pos = [self.start_position_usteps] * (self.dark_frames + min(self.frames, 1))
        for k in range(1, self.frames):
            step = self.coarse_step_usteps if k - 1 < self.coarse_frames else (
                self.fine_step_usteps)
            pos.append(pos[-1] + step)
        return tuple(pos)


@_register(0x07, "NACK", "both")
@dataclass(frozen=True)
class Nack(Message):
    """Refusal of a valid, received message (e.g. a STEP_REQ during a HW_TRIGGER scan)."""

    refused_msg_id: int = _wire("u8", "", "msg_id of the refused message",
                                accept="a message id of this version (0x01..0x07)")
    refused_seq: int = _wire("u16", "", "seq of the refused message")
    reason: NackReason = _wire("u8", "", "why it was refused", enum=NackReason)


# --------------------------------------------------------------------------------------------
# Field validation
# --------------------------------------------------------------------------------------------
#
# A frame whose CRC matches can still be wrong: a corruption that is not one of the errors the
# CRC detects for certain passes CRC-32C with probability 2**-32, and a peer may have a bug.
# These checks reject values no sender of this protocol version can produce, at the cost of a
# few comparisons per frame. Every rule follows from the field documentation above: enum fields
# hold one of their members, flag fields only known bits, a LOST pose is all NaN and a tracked
# one finite, a PROFILE variable is finite exactly when its known bit is set, a SCAN_CTRL
# carries a schedule only in a hardware-triggered START. The checks see the raw values in field
# order (ints and floats as unpacked); each returns the text of the rule broken, one of
# FIELD_RULES (the C header's dv_check_* functions apply the same rules).


def _values(enum: type[IntEnum]) -> str:
    v = sorted(int(m) for m in enum)
    return ", ".join(map(str, v)) if len(v) < 3 or v != list(range(v[0], v[-1] + 1)) else (
        f"{v[0]}..{v[-1]}")


def _index(cls: type[Message], name: str) -> int:
    return cls._NAMES.index(name)


_R_HB = (
    f"sender is not a Node ({_values(Node)})",
    f"state is not a RigState ({_values(RigState)})",
    "last_scan_frame is neither -1 nor a frame index 0..65535",
    "a PC2 HEARTBEAT (sender 2) with stepper_position_usteps other than 0 or last_scan_frame "
    "other than -1",
)
_R_POSE = (
    f"status is not a PoseStatus ({_values(PoseStatus)})",
    "status TRACKED or REACQUIRED with x_c_mm, y_c_mm, x_b_mm, y_b_mm or x_a_mm not finite "
    "(NaN or infinite)",
    "status TRACKED or REACQUIRED with heading_deg outside -180..180 (or NaN)",
    "status TRACKED or REACQUIRED with v_b_mm_s infinite",
    f"height_status is not a HeightStatus ({_values(HeightStatus)})",
    "height_status UNKNOWN with z_c_mm, z_b_mm or pitch_deg not NaN",
    "height_status ASSUMED or MEASURED with z_c_mm or z_b_mm not finite, or pitch_deg outside "
    "-90..90 (or NaN)",
    "status LOST with a float that is not NaN, or with height_status other than UNKNOWN",
)
_R_PROFILE = (
    "valid_mask has a bit that is not a ProfileValid bit",
    "valid_mask sets more than one of a variable's three bits (known, sparse, past the edge)",
    "a height is infinite",
    "a height is NaN while its known bit is set, or a number while its known bit is clear",
)
_R_STEP_DONE = (f"status is not a StepStatus ({_values(StepStatus)})",)
_R_SCAN = (
    f"command is not a ScanCommand ({_values(ScanCommand)})",
    f"mode is not a ScanMode ({_values(ScanMode)})",
    "a command other than START, or a STEPPED START, with mode or a schedule field "
    "(start_position_usteps .. exposure_us) other than 0",
    "a HW_TRIGGER START with frames 0, coarse_frames > frames, a step of 0, frame_period_ms 0, "
    "exposure_us 0 or >= 1000 x frame_period_ms, or dark_frames + frames > 65536",
)
_R_NACK = (
    "refused_msg_id is not a message id of this version",
    f"reason is not a NackReason ({_values(NackReason)})",
)

#: The field checks by message name: each text names the values rejected. A validating
#: :class:`Decoder` rejects a frame that breaks one; :func:`field_error` returns the one broken.
#: STEP_REQ has none: every value is possible (PC1 checks the frame index and the range).
FIELD_RULES: dict[str, tuple[str, ...]] = {
    "HEARTBEAT": _R_HB, "POSE": _R_POSE, "PROFILE": _R_PROFILE, "STEP_REQ": (),
    "STEP_DONE": _R_STEP_DONE, "SCAN_CTRL": _R_SCAN, "NACK": _R_NACK,
}

_PROFILE_ALL_BITS = int(functools.reduce(operator.or_, ProfileValid))
_KNOWN_BITS = 0x7F


def _make_heartbeat_check() -> Callable[[tuple[Any, ...]], str | None]:
    i_sender, i_state = _index(Heartbeat, "sender"), _index(Heartbeat, "state")
    i_pos = _index(Heartbeat, "stepper_position_usteps")
    i_last = _index(Heartbeat, "last_scan_frame")
    nodes, states = frozenset(map(int, Node)), frozenset(map(int, RigState))

    def check(v: tuple[Any, ...]) -> str | None:
        if v[i_sender] not in nodes:
            return _R_HB[0]
        if v[i_state] not in states:
            return _R_HB[1]
        if not -1 <= v[i_last] <= 0xFFFF:
            return _R_HB[2]
        if v[i_sender] == Node.PC2 and (v[i_pos] != 0 or v[i_last] != -1):
            return _R_HB[3]
        return None

    return check


def _make_pose_check() -> Callable[[tuple[Any, ...]], str | None]:
    names = ("x_c_mm", "y_c_mm", "x_b_mm", "y_b_mm", "heading_deg", "v_b_mm_s", "x_a_mm",
             "status", "z_c_mm", "z_b_mm", "pitch_deg", "height_status")
    i0 = _index(Pose, "x_c_mm")
    if Pose._NAMES[i0:] != names:
        raise AssertionError("POSE fields moved: update _make_pose_check")
    lost, tracked, reacquired = map(int, (PoseStatus.LOST, PoseStatus.TRACKED,
                                          PoseStatus.REACQUIRED))
    unknown = int(HeightStatus.UNKNOWN)
    heights = frozenset(map(int, HeightStatus))
    inf, ninf = math.inf, -math.inf

    def check(v: tuple[Any, ...]) -> str | None:
        x_c, y_c, x_b, y_b, heading, v_b, x_a, status, z_c, z_b, pitch, hs = v[i0:]
        if status == tracked or status == reacquired:
            # NaN != NaN; x - x is NaN for an infinity too
            if (x_c - x_c != 0.0 or y_c - y_c != 0.0 or x_b - x_b != 0.0 or y_b - y_b != 0.0
                    or x_a - x_a != 0.0):
                return _R_POSE[1]
            if not -180.0 <= heading <= 180.0:
                return _R_POSE[2]
            if v_b == inf or v_b == ninf:
                return _R_POSE[3]
            if hs == unknown:
                if z_c == z_c or z_b == z_b or pitch == pitch:
                    return _R_POSE[5]
                return None
            if hs not in heights:
                return _R_POSE[4]
            if z_c - z_c != 0.0 or z_b - z_b != 0.0 or not -90.0 <= pitch <= 90.0:
                return _R_POSE[6]
            return None
        if status == lost:
            for x in v[i0:i0 + 7]:
                if x == x:
                    return _R_POSE[7]
            if hs != unknown or z_c == z_c or z_b == z_b or pitch == pitch:
                return _R_POSE[7]
            return None
        return _R_POSE[0]

    return check


def _make_profile_check() -> Callable[[tuple[Any, ...]], str | None]:
    i_mask = _index(Profile, "valid_mask")
    idx = [_index(Profile, name) for name in PROFILE_VARIABLES]
    i0, i1 = idx[0], idx[-1] + 1
    if idx != list(range(i0, i1)) or len(idx) != 7:
        raise AssertionError("PROFILE fields moved: update _make_profile_check")
    inf, ninf = math.inf, -math.inf
    s1, s2 = PROFILE_SPARSE_SHIFT, PROFILE_PAST_EDGE_SHIFT

    def check(v: tuple[Any, ...]) -> str | None:
        mask = v[i_mask]
        if mask & ~_PROFILE_ALL_BITS:
            return _R_PROFILE[0]
        known, sparse, edge = mask & _KNOWN_BITS, (mask >> s1) & _KNOWN_BITS, mask >> s2
        if known & sparse or known & edge or sparse & edge:
            return _R_PROFILE[1]
        h = v[i0:i1]
        if inf in h or ninf in h:
            return _R_PROFILE[2]
        a, b, c, d, e, f, g = h
        nan = ((a != a) | (b != b) << 1 | (c != c) << 2 | (d != d) << 3 | (e != e) << 4
               | (f != f) << 5 | (g != g) << 6)
        if nan != _KNOWN_BITS & ~known:
            return _R_PROFILE[3]
        return None

    return check


def _make_enum_check(
    cls: type[Message], name: str, enum: type[IntEnum], reason: str
) -> Callable[[tuple[Any, ...]], str | None]:
    i = _index(cls, name)
    values = frozenset(map(int, enum))

    def check(v: tuple[Any, ...]) -> str | None:
        return None if v[i] in values else reason

    return check


def _make_scan_ctrl_check() -> Callable[[tuple[Any, ...]], str | None]:
    names = ("scan_id", "command", "mode", "start_position_usteps", "dark_frames", "frames",
             "coarse_frames", "coarse_step_usteps", "fine_step_usteps", "frame_period_ms",
             "exposure_us")
    if ScanCtrl._NAMES != names:
        raise AssertionError("SCAN_CTRL fields moved: update _make_scan_ctrl_check")
    commands, modes = frozenset(map(int, ScanCommand)), frozenset(map(int, ScanMode))
    start, hw = int(ScanCommand.START), int(ScanMode.HW_TRIGGER)

    def check(v: tuple[Any, ...]) -> str | None:
        _, command, mode, pos, dark, frames, coarse, c_step, f_step, period, exposure = v
        if command not in commands:
            return _R_SCAN[0]
        if mode not in modes:
            return _R_SCAN[1]
        if command != start or mode != hw:
            if mode or pos or dark or frames or coarse or c_step or f_step or period or exposure:
                return _R_SCAN[2]
            return None
        if (frames == 0 or coarse > frames or c_step == 0 or f_step == 0 or period == 0
                or exposure == 0 or exposure >= 1000 * period or dark + frames > 0x10000):
            return _R_SCAN[3]
        return None

    return check


def _make_nack_check() -> Callable[[tuple[Any, ...]], str | None]:
    i_id, i_reason = _index(Nack, "refused_msg_id"), _index(Nack, "reason")
    known_ids = frozenset(MESSAGES)
    reasons = frozenset(map(int, NackReason))

    def check(v: tuple[Any, ...]) -> str | None:
        if v[i_id] not in known_ids:
            return _R_NACK[0]
        if v[i_reason] not in reasons:
            return _R_NACK[1]
        return None

    return check


Heartbeat._CHECK = staticmethod(_make_heartbeat_check())  # type: ignore[assignment]
Pose._CHECK = staticmethod(_make_pose_check())  # type: ignore[assignment]
Profile._CHECK = staticmethod(_make_profile_check())  # type: ignore[assignment]
StepDone._CHECK = staticmethod(  # type: ignore[assignment]
    _make_enum_check(StepDone, "status", StepStatus, _R_STEP_DONE[0]))
ScanCtrl._CHECK = staticmethod(_make_scan_ctrl_check())  # type: ignore[assignment]
Nack._CHECK = staticmethod(_make_nack_check())  # type: ignore[assignment]
# STEP_REQ: every value is possible (PC1 checks the sequence of frame indices and its range).


def field_error(msg: Message) -> str | None:
    """The rule of :data:`FIELD_RULES` that ``msg``'s field values break, or None if valid.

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
    crc = _crc32c(body, cls._CRC_INIT)
    return b"\x00" + cobs_encode(body + crc.to_bytes(4, "little")) + b"\x00"


def encode_raw(msg_id: int, seq: int, payload: bytes, *, schema: int | None = None) -> bytes:
    """Wire frame from raw parts (tests, tools, simulating a peer with another layout).

    ``schema`` defaults to the registered schema byte of ``msg_id`` (0 for an unknown id).
    No length check is made.
    """
    if schema is None:
        cls = MESSAGES.get(msg_id)
        schema = cls.SCHEMA if cls is not None else 0
    body = struct.pack("<BH", msg_id, seq) + bytes(payload)
    crc = frame_crc(schema, body)
    return b"\x00" + cobs_encode(body + crc.to_bytes(4, "little")) + b"\x00"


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
        raise FieldError(f"{cls.NAME}: {reason or 'impossible field values'}")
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
        # CRC-32C over the schema byte, msg_id..payload, then the received CRC: the residue
        # is CRC32C_RESIDUE exactly when the received CRC matches.
        if _crc32c(body, cls._CRC_INIT) != CRC32C_RESIDUE:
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
