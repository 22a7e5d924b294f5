"""Known-answer frames: one per message, its bytes written out here from the wire
specification's tables (docs/wire-protocol.md: offsets, types, schema bytes, the CRC-32C and
COBS definitions), not produced by the generator (dozervision.link.protocol) or the header.

Each frame is decoded by Python and by a C program built on include/dozervision_protocol.h,
and encoded by Python; a CRC-32C and a COBS written here from the specification's definitions
check that the literals themselves are consistent.
"""

from __future__ import annotations

import math
import struct
import subprocess

import pytest

from dozervision.link import protocol as p

NAN = math.nan

# (message, msg_id, schema byte from the table, seq, {field: value} in the table's order,
#  payload bytes by offset, the frame on the wire with its delimiters)
KNOWN = [
    ("HEARTBEAT", 0x01, 0xF3, 258,
     {"protocol_version": 2, "sender": 1, "state": 2, "uptime_ms": 123456, "rx_crc_errors": 3,
      "rx_seq_gaps": 4, "rx_frames_ok": 5000, "stepper_position_usteps": 12345,
      "last_scan_frame": 274},
     "02 01 02 40e20100 03000000 04000000 88130000 39300000 12010000",
     "00 0a 01 02 01 02 01 02 40 e2 01 02 03 01 01 02 04 01 01 03 88 13 01 03 39 30 01 03 12 01"
     " 01 05 51 dd 3e 89 00"),
    ("POSE", 0x02, 0x04, 17,
     {"capture_time_us": 1_000_000_007, "age_us": 2500, "frame": 42, "x_c_mm": 612.5,
      "y_c_mm": -250.25, "x_b_mm": 790.0, "y_b_mm": -260.0, "heading_deg": -4.25,
      "v_b_mm_s": 12.5, "x_a_mm": 890.0, "status": 0, "z_c_mm": 190.0, "z_b_mm": 190.0,
      "pitch_deg": 0.0, "height_status": 1},
     "07ca9a3b00000000 c4090000 2a000000 00201944 00407ac3 00804544 000082c3 000088c0 00004841"
     " 00805e44 00 00003e43 00003e43 00000000 01",
     "00 03 02 11 05 07 ca 9a 3b 01 01 01 03 c4 09 01 02 2a 01 01 01 04 20 19 44 04 40 7a c3 04"
     " 80 45 44 01 03 82 c3 01 03 88 c0 01 03 48 41 04 80 5e 44 01 01 03 3e 43 01 03 3e 43 01 01"
     " 01 06 01 3a 24 67 e7 00"),
    ("PROFILE", 0x03, 0x69, 65535,
     {"frame": 42, "capture_time_us": 1_000_000_007, "h_a_mm": 1.5, "h_b_mm": -0.75,
      "h_c_mm": 3.0, "h_r_l_mm": NAN, "h_r_r_mm": 2.25, "h_r_mm": NAN, "h_dr_mm": NAN,
      # H_A | H_B | H_C | H_R_R | H_R_L_SPARSE | H_R_PAST_EDGE | H_DR_PAST_EDGE
      "valid_mask": 1 | 2 | 4 | 16 | 2048 | 2097152 | 4194304},
     "2a000000 07ca9a3b00000000 0000c03f 000040bf 00004040 0000c07f 00001040 0000c07f 0000c07f"
     " 17086000",
     "00 05 03 ff ff 2a 01 01 05 07 ca 9a 3b 01 01 01 01 01 03 c0 3f 01 03 40 bf 01 03 40 40 01"
     " 03 c0 7f 01 03 10 40 01 03 c0 7f 01 06 c0 7f 17 08 60 05 34 3e 59 fb 00"),
    # the specification's worked example ("A frame, byte by byte")
    ("STEP_REQ", 0x04, 0xD9, 3,
     {"scan_id": 7, "frame_index": 3, "target_position_usteps": 6},
     "0700 0300 06000000",
     "00 03 04 03 02 07 02 03 02 06 01 01 05 8f da 1a 24 00"),
    ("STEP_DONE", 0x05, 0xD4, 0,
     {"scan_id": 7, "frame_index": 3, "status": 1, "actual_position_usteps": -6},
     "0700 0300 01 faffffff",
     "00 02 05 01 02 07 02 03 0a 01 fa ff ff ff 4a b9 dd ca 00"),
    ("SCAN_CTRL", 0x06, 0x5A, 9,
     {"scan_id": 300, "command": 1, "mode": 1, "start_position_usteps": -120, "dark_frames": 2,
      "frames": 275, "coarse_frames": 60, "coarse_step_usteps": 2, "fine_step_usteps": 1,
      "frame_period_ms": 120, "exposure_us": 8000},
     "2c01 01 01 88ffffff 02 1301 3c00 02 01 7800 401f0000",
     "00 03 06 09 0d 2c 01 01 01 88 ff ff ff 02 13 01 3c 04 02 01 78 03 40 1f 01 05 bd bb 61 72"
     " 00"),
    ("NACK", 0x07, 0x83, 4660,
     {"refused_msg_id": 4, "refused_seq": 4099, "reason": 1},
     "04 0310 01",
     "00 0c 07 34 12 04 03 10 01 43 3f 27 2a 00"),
]
IDS = [k[0] for k in KNOWN]


def _hex(text: str) -> bytes:
    return bytes.fromhex(text.replace(" ", ""))


def _crc32c(data: bytes) -> int:
    """CRC-32C bit by bit, as the specification defines it (reflected 0x82F63B78, init and
    final XOR 0xFFFFFFFF)."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0x82F63B78 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def _cobs_decode(enc: bytes) -> bytes:
    out, i = bytearray(), 0
    while i < len(enc):
        code = enc[i]
        out += enc[i + 1:i + code]
        i += code
        if code < 0xFF and i < len(enc):
            out.append(0)
    return bytes(out)


def _same(a: float | int, b: float | int) -> bool:
    return (isinstance(a, float) and math.isnan(a) and math.isnan(b)) or a == b


def test_the_specification_check_values():
    assert _crc32c(b"123456789") == 0xE3069283
    assert _crc32c(b"STEP_REQ uint16_t scan_id uint16_t frame_index int32_t "
                   b"target_position_usteps ") == 0x0D581D91


@pytest.mark.parametrize(("name", "msg_id", "schema", "seq", "fields", "payload", "wire"),
                         KNOWN, ids=IDS)
def test_the_literal_frame_is_the_specified_bytes(name, msg_id, schema, seq, fields, payload,
                                                  wire):
    """Delimiters, COBS, msg_id, seq, the payload by offset and the CRC-32C over the schema
    byte and the body, each checked here without the package."""
    frame = _hex(wire)
    assert frame[0] == 0 and frame[-1] == 0 and 0 not in frame[1:-1]
    body = _cobs_decode(frame[1:-1])
    assert body[0] == msg_id and int.from_bytes(body[1:3], "little") == seq
    assert body[3:-4] == _hex(payload)
    assert int.from_bytes(body[-4:], "little") == _crc32c(bytes([schema]) + body[:-4])


@pytest.mark.parametrize(("name", "msg_id", "schema", "seq", "fields", "payload", "wire"),
                         KNOWN, ids=IDS)
def test_python_decodes_and_encodes_the_known_frames(name, msg_id, schema, seq, fields,
                                                     payload, wire):
    cls = p.MESSAGES[msg_id]
    assert cls.NAME == name and cls.PAYLOAD_SIZE == len(_hex(payload))
    assert [f.name for f in cls.FIELDS] == list(fields)
    msg, got_seq = p.decode(_hex(wire), validate=True)
    assert type(msg) is cls and got_seq == seq
    for key, want in fields.items():
        assert _same(getattr(msg, key), want), (key, getattr(msg, key), want)
    assert p.encode(cls(**fields), seq) == _hex(wire)


def _c_line(msg_id: int, seq: int, fields: dict) -> str:
    parts = [str(msg_id), str(seq)]
    for v in fields.values():
        parts.append(struct.pack(">f", v).hex() if isinstance(v, float) else str(v))
    return " ".join(parts)


def test_the_c_header_decodes_the_known_frames(c_header_program):
    res = subprocess.run([str(c_header_program), "decode"], capture_output=True, text=True,
                         input="".join(_hex(k[6]).hex() + "\n" for k in KNOWN), timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout.splitlines() == [_c_line(k[1], k[3], k[4]) for k in KNOWN]


def test_the_c_header_accepts_the_known_frames_with_its_field_checks(c_header_program,
                                                                     tmp_path):
    stream = tmp_path / "known.bin"
    stream.write_bytes(b"".join(_hex(k[6]) for k in KNOWN))
    res = subprocess.run([str(c_header_program), "stream", str(stream)], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert lines[:-1] == ["OK " + _c_line(k[1], k[3], k[4]) for k in KNOWN]
    assert lines[-1] == f"TOTAL {len(KNOWN)} 0 0 0 0 0"
