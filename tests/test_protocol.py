"""Tests of dozervision.link.protocol (PC1 <-> PC2 serial protocol) and of the texts generated
from it (dozervision.link.protocol_docs: the C header, the manual's message tables)."""

from __future__ import annotations

import collections
import importlib.util
import math
import random
import re
import struct
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dozervision.link import protocol as p
from dozervision.link.protocol_docs import c_header, message_table_markdown

ROOT = Path(__file__).resolve().parents[1]
HEADER = ROOT / "include" / "dozervision_protocol.h"
C_TEST = ROOT / "tests" / "c" / "test_header.c"
CLASSES = [p.MESSAGES[k] for k in sorted(p.MESSAGES)]


def _load_fuzz():
    """benchmarks/bench_protocol.py (its message generator, corruptors and fuzz loop)."""
    path = ROOT / "benchmarks" / "bench_protocol.py"
    spec = importlib.util.spec_from_file_location("bench_protocol", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("bench_protocol", mod)
    spec.loader.exec_module(mod)
    return mod


fuzz = _load_fuzz()


# --------------------------------------------------------------------------------------------
# Strategies and helpers
# --------------------------------------------------------------------------------------------

_INT_RANGES = {
    "u8": (0, 0xFF),
    "u16": (0, 0xFFFF),
    "u32": (0, 0xFFFF_FFFF),
    "u64": (0, 2**64 - 1),
    "i32": (-(2**31), 2**31 - 1),
}


def _field_strategy(f: p.FieldInfo) -> st.SearchStrategy:
    if f.wire_type == "f32":
        return st.floats(width=32, allow_nan=True, allow_infinity=True)
    lo, hi = _INT_RANGES[f.wire_type]
    return st.integers(lo, hi)


def message_of(cls: type[p.Message]) -> st.SearchStrategy[p.Message]:
    return st.builds(cls, *[_field_strategy(f) for f in cls.FIELDS])


any_message = st.sampled_from(CLASSES).flatmap(message_of)
seqs = st.integers(0, 0xFFFF)


def same(a: p.Message, b: p.Message) -> bool:
    """Field-by-field equality where NaN equals NaN (floats compared as f32)."""
    if type(a) is not type(b):
        return False
    for f in a.FIELDS:
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.wire_type == "f32" and math.isnan(x) and math.isnan(y):
            continue
        if x != y:
            return False
    return True


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def example(cls: type[p.Message]) -> p.Message:
    """A fixed, representative message of each type."""
    return {
        p.Heartbeat: p.Heartbeat(1, p.Node.PC1, p.RigState.SCANNING, 123456, 7, 3, 99999,
                                 -1234, 41),
        p.Pose: p.Pose(1_700_000_123_456, 2100, 4242, 512.25, 250.5, 600.75, 255.0, 1.5,
                       -35.25, 750.125, p.PoseStatus.TRACKED, 190.5, 189.25, -0.5,
                       p.HeightStatus.MEASURED),
        p.Profile: p.Profile(4242, 1_700_000_123_456, 12.5, 8.25, 3.0, 20.5, 19.75, 20.125,
                             11.875, 127),
        p.StepReq: p.StepReq(7, 61, 122),
        p.StepDone: p.StepDone(7, 61, p.StepStatus.OK, 122),
        p.ScanCtrl: p.ScanCtrl.hw_trigger_start(
            7, start_position_usteps=-300, frames=275, coarse_frames=60, coarse_step_usteps=2,
            fine_step_usteps=1, frame_period_ms=62, exposure_us=8000),
        p.Nack: p.Nack(p.StepReq.MSG_ID, 812, p.NackReason.BAD_STATE),
    }[cls]


def synced() -> p.Decoder:
    d = p.Decoder()
    d.feed(b"\x00")
    return d


# --------------------------------------------------------------------------------------------
# CRC and COBS
# --------------------------------------------------------------------------------------------


def test_crc_check_value():
    assert p.crc32c(b"123456789") == p.CRC32C_CHECK == 0xE3069283
    assert p.crc32c_table(b"123456789") == 0xE3069283
    assert p.crc32c(b"") == 0
    assert p.crc32c(b"6789", p.crc32c(b"12345")) == 0xE3069283


@given(st.binary(max_size=300), st.integers(0, 0xFFFF_FFFF))
def test_crc_fast_equals_table(data, init):
    assert p.crc32c(data, init) == p.crc32c_table(data, init)
    # the receiver's test: a body followed by its CRC (little-endian) leaves the residue
    crc = p.crc32c(data, init)
    assert p.crc32c(data + crc.to_bytes(4, "little"), init) == p.CRC32C_RESIDUE


def test_crc_table_is_reflected_castagnoli():
    assert p.CRC32C_TABLE[1] == 0xF26B8303 and p.CRC32C_TABLE[128] == 0x82F63B78
    assert len(p.CRC32C_TABLE) == 256


def test_frame_crc_starts_with_the_schema_byte():
    body = bytes([p.StepReq.MSG_ID]) + (3).to_bytes(2, "little") + p.StepReq(7, 3, 6).pack()
    crc = p.frame_crc(p.StepReq.SCHEMA, body)
    assert crc == p.crc32c(bytes([p.StepReq.SCHEMA]) + body)
    frame = p.encode(p.StepReq(7, 3, 6), 3)
    assert p.cobs_decode(frame[1:-1]) == body + crc.to_bytes(4, "little")


_WIKI = bytes(range(1, 256))  # 01 02 .. FF
COBS_VECTORS = [  # Wikipedia "Consistent Overhead Byte Stuffing", encoding examples 1-11
    (b"\x00", b"\x01\x01"),
    (b"\x00\x00", b"\x01\x01\x01"),
    (b"\x00\x11\x00", b"\x01\x02\x11\x01"),
    (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
    (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
    (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
    (_WIKI[:254], b"\xff" + _WIKI[:254]),
    (b"\x00" + _WIKI[:254], b"\x01\xff" + _WIKI[:254]),
    (_WIKI, b"\xff" + _WIKI[:254] + b"\x02\xff"),
    (_WIKI[1:] + b"\x00", b"\xff" + _WIKI[1:] + b"\x01\x01"),
    (_WIKI[2:] + b"\x00\x01", b"\xfe" + _WIKI[2:] + b"\x02\x01"),
    (b"", b"\x01"),
]


@pytest.mark.parametrize(("raw", "enc"), COBS_VECTORS)
def test_cobs_vectors(raw, enc):
    assert p.cobs_encode(raw) == enc
    assert p.cobs_decode(enc) == raw
    assert len(enc) <= p.cobs_max_encoded_size(len(raw))


@given(st.binary(max_size=1200))
def test_cobs_roundtrip(data):
    enc = p.cobs_encode(data)
    assert b"\x00" not in enc
    assert len(enc) <= p.cobs_max_encoded_size(len(data))
    assert p.cobs_decode(enc) == data
    assert p._cobs_decode_general(enc) == data


@pytest.mark.parametrize("bad", [b"", b"\x05\x11\x22", b"\x02\x00", b"\x03\x11\x22\x03\x33",
                                 b"\xff\x01"])
def test_cobs_decode_rejects(bad):
    with pytest.raises(p.CobsError):
        p.cobs_decode(bad)


# --------------------------------------------------------------------------------------------
# Messages and round trips
# --------------------------------------------------------------------------------------------


@settings(max_examples=300)
@given(any_message, seqs)
def test_roundtrip_every_message(msg, seq):
    frame = p.encode(msg, seq)
    assert frame[0] == 0 and frame[-1] == 0 and b"\x00" not in frame[1:-1]
    assert len(frame) == p.frame_size(type(msg))  # always exact below 254 bytes
    got = p.decode(frame)
    assert got.seq == seq and same(got.msg, msg)
    (again,) = synced().feed_frames(frame)
    assert again.seq == seq and same(again.msg, msg)
    assert same(type(msg).unpack(msg.pack()), msg)


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.NAME)
def test_roundtrip_examples_exact(cls):
    msg = example(cls)
    for seq in (0, 1, 0x7FFF, 0xFFFF):
        assert p.decode(p.encode(msg, seq)) == (msg, seq)
    assert p.Decoder().feed(p.encode(msg, 5)) == [msg]


def test_lost_pose_is_nan_and_roundtrips():
    msg = p.Pose.lost(capture_time_us=10**12, age_us=1800, frame=77)
    got = p.decode(p.encode(msg, 3)).msg
    assert got.status is p.PoseStatus.LOST
    assert (got.capture_time_us, got.age_us, got.frame) == (10**12, 1800, 77)
    floats = [getattr(got, f.name) for f in p.Pose.FIELDS if f.wire_type == "f32"]
    assert len(floats) == 10 and all(math.isnan(v) for v in floats)
    assert got.height_status is p.HeightStatus.UNKNOWN and p.field_error(got) is None


def test_pose_defaults_keep_an_eleven_field_pose_valid():
    """The tracking session builds POSEs from the first 11 fields: the heights default to
    unknown (NaN, UNKNOWN), which the field checks accept."""
    pose = p.Pose(5, 0, 9, 1.0, 2.0, 3.0, 4.0, 5.0, math.nan, 7.0, p.PoseStatus.REACQUIRED)
    assert math.isnan(pose.z_c_mm) and math.isnan(pose.z_b_mm) and math.isnan(pose.pitch_deg)
    assert pose.height_status is p.HeightStatus.UNKNOWN and p.field_error(pose) is None
    assert same(p.decode(p.encode(pose, 1), validate=True).msg, pose)


def test_enums_decoded_and_unknown_values_kept():
    hb = p.decode(p.encode(example(p.Heartbeat), 1)).msg
    assert hb.sender is p.Node.PC1 and hb.state is p.RigState.SCANNING
    newer = p.Heartbeat(1, 2, 9, 0, 0, 0, 0)  # a state this version does not know
    got = p.decode(p.encode(newer, 1)).msg
    assert got.state == 9 and not isinstance(got.state, p.RigState)
    assert got.stepper_position_usteps == 0 and got.last_scan_frame == -1  # PC2 defaults


def test_profile_from_heights_sets_mask():
    prof = p.Profile.from_heights(5, 6, h_b_mm=1.5, h_r_l_mm=2.0, h_r_r_mm=None,
                                  h_dr_mm=math.nan)
    assert prof.valid_mask == p.ProfileValid.H_B | p.ProfileValid.H_R_L
    assert prof.is_known("h_b_mm") and not prof.is_known("h_r_r_mm")
    assert math.isnan(prof.h_a_mm) and math.isnan(prof.h_dr_mm) and prof.h_b_mm == 1.5
    got = p.decode(p.encode(prof, 0)).msg
    assert isinstance(got.valid_mask, p.ProfileValid) and got.valid_mask == prof.valid_mask
    with pytest.raises(TypeError):
        p.Profile.from_heights(1, 2, h_x_mm=1.0)


def test_profile_says_why_a_variable_is_unknown():
    prof = p.Profile.from_heights(5, 6, h_b_mm=1.5, sparse=["h_a_mm", "h_r_mm"],
                                  past_edge=["h_dr_mm"])
    V = p.ProfileValid
    assert prof.valid_mask == V.H_B | V.H_A_SPARSE | V.H_R_SPARSE | V.H_DR_PAST_EDGE
    assert int(prof.valid_mask) == (1 << 1) | (1 << 8) | (1 << 13) | (1 << 22)
    states = {n: prof.variable_state(n) for n in p.PROFILE_VARIABLES}
    assert states == {"h_a_mm": "sparse", "h_b_mm": "known", "h_c_mm": "unknown",
                      "h_r_l_mm": "unknown", "h_r_r_mm": "unknown", "h_r_mm": "sparse",
                      "h_dr_mm": "past_edge"}
    got = p.decode(p.encode(prof, 0), validate=True).msg
    assert got.valid_mask == prof.valid_mask and got.variable_state("h_dr_mm") == "past_edge"
    with pytest.raises(ValueError, match="known"):
        p.Profile.from_heights(1, 2, h_b_mm=1.0, sparse=["h_b_mm"])
    with pytest.raises(ValueError, match="not both"):
        p.Profile.from_heights(1, 2, sparse=["h_c_mm"], past_edge=["h_c_mm"])
    with pytest.raises(TypeError):
        p.Profile.from_heights(1, 2, past_edge=["h_z_mm"])


def test_hw_trigger_schedule_is_the_rig_s_frame_positions():
    """The HW_TRIGGER START of the reference scan: one laser-off frame, then 275 frames 2
    microsteps apart for the first 60 steps and 1 after (dozervision.config's schedule)."""
    from dozervision.config import default_rig

    laser = default_rig().laser
    msg = p.ScanCtrl.hw_trigger_start(
        3, start_position_usteps=1000, frames=laser.frames, coarse_frames=laser.coarse_frames,
        coarse_step_usteps=laser.coarse_step_microsteps,
        fine_step_usteps=laser.fine_step_microsteps, frame_period_ms=62, exposure_us=5000)
    assert p.field_error(msg) is None
    pos = msg.frame_positions()
    assert len(pos) == 1 + laser.frames and pos[0] == pos[1] == 1000
    assert tuple(x - 1000 for x in pos[1:]) == laser.frame_microsteps()
    assert p.decode(p.encode(msg, 0), validate=True).msg == msg


def test_heartbeat_from_stats_wraps_counters():
    stats = p.DecoderStats(frames_ok=2**32 + 5, crc_errors=3, seq_gaps=2**33 + 1)
    hb = p.Heartbeat.from_stats(stats, state=p.RigState.TRACKING, uptime_ms=2**32 + 10)
    assert (hb.rx_frames_ok, hb.rx_crc_errors, hb.rx_seq_gaps, hb.uptime_ms) == (5, 3, 1, 10)
    assert hb.sender is p.Node.PC2 and hb.protocol_version == p.PROTOCOL_VERSION
    assert p.decode(p.encode(hb, 0)).msg == hb


@pytest.mark.parametrize(
    ("msg", "seq", "field"),
    [
        (p.StepReq(70000, 0, 0), 0, "scan_id"),
        (p.StepReq(0, 0, 2**31), 0, "target_position_usteps"),
        (p.ScanCtrl(1, 256), 0, "command"),
        (p.Nack(-1, 0, 1), 0, "refused_msg_id"),
        (p.Pose(0, 0, 0, 1e39, 0, 0, 0, 0, 0, 0, 0), 0, "x_c_mm"),
        (p.StepReq(0, 0, 1.5), 0, "target_position_usteps"),
        (p.StepReq(0, 0, 0), 65536, "seq"),
    ],
)
def test_encode_rejects_out_of_range(msg, seq, field):
    with pytest.raises(ValueError, match=field):
        p.encode(msg, seq)


def test_encoder_counts_per_message_id_and_wraps():
    enc = p.Encoder(first_seq=0xFFFE)
    d = synced()
    frames = [enc.encode(p.StepReq(1, i, i)) for i in range(4)] + [enc.encode(p.ScanCtrl(1, 1))]
    got = d.feed_frames(b"".join(frames))
    assert [f.seq for f in got] == [0xFFFE, 0xFFFF, 0, 1, 0xFFFE]
    assert enc.next_seq(p.StepReq) == 2 and enc.next_seq(p.Nack) == 0xFFFE
    assert d.stats().seq_gaps == 0 and d.stats().seq_resets == 0


def test_decode_raises_specific_errors():
    good = p.encode(example(p.StepDone), 1)
    body = p.cobs_decode(good[1:-1])
    with pytest.raises(p.CrcError):
        p.decode(b"\x00" + p.cobs_encode(body[:-1] + bytes([body[-1] ^ 1])) + b"\x00")
    with pytest.raises(p.LengthError):
        p.decode(p.encode_raw(p.StepDone.MSG_ID, 1, bytes(8)))
    with pytest.raises(p.UnknownIdError):
        p.decode(p.encode_raw(0xEE, 1, bytes(8), schema=0))
    with pytest.raises(p.CobsError):
        p.decode(b"\x00\x09\x01\x02\x00")
    with pytest.raises(p.ProtocolError):
        p.decode(b"\x00\x00")


# --------------------------------------------------------------------------------------------
# Layout, schema bytes, documentation table
# --------------------------------------------------------------------------------------------


def test_message_table():
    rows = p.message_table()
    assert [r.msg_id for r in rows] == sorted(p.MESSAGES) and len(rows) == 7
    expected_payload = {"HEARTBEAT": 27, "POSE": 58, "PROFILE": 44, "STEP_REQ": 8,
                        "STEP_DONE": 9, "SCAN_CTRL": 21, "NACK": 4}
    for r in rows:
        assert r.payload_size == expected_payload[r.name] == r.cls.PAYLOAD_SIZE
        offsets = [f.offset for f in r.fields]
        assert offsets == [sum(f.size for f in r.fields[:i]) for i in range(len(r.fields))]
        assert r.body_size == r.payload_size + 7  # msg_id, seq, CRC-32C
        assert r.frame_size == r.payload_size + 10 == p.frame_size(r.cls)  # COBS +1, 2 x 0x00
        assert r.max_rate_hz == pytest.approx(11520 / r.frame_size)
        assert p.max_rate_hz(r.cls, baud=9600) == pytest.approx(960 / r.frame_size)
        assert r.cls.MSG_ID == r.msg_id and r.schema == r.cls.SCHEMA
        assert all(f.unit or f.wire_type != "f32" for f in r.fields)  # every float has a unit
    # one POSE + one PROFILE per 16 Hz tracker frame: < 20 % of the line, and with both
    # sides' heartbeats (5 Hz each way, PC2's on this direction) still < 20 %
    size = {r.name: r.frame_size for r in rows}
    assert (size["POSE"] + size["PROFILE"]) * 16 / 11520 < 0.17
    assert ((size["POSE"] + size["PROFILE"]) * 16 + size["HEARTBEAT"] * p.HEARTBEAT_HZ) / (
        11520) < 0.19
    md = message_table_markdown()
    assert "| 0x02 | POSE | PC2->PC1 | 58 | 68 | 169 |" in md
    assert "| 44 | `status` | u8 | - | how the pose was found | PoseStatus: 0 TRACKED, " in md


def test_generated_page_has_every_enum_value_and_rule():
    md = message_table_markdown()
    from dozervision.link.protocol_docs import ENUM_DOCS

    for enum in ENUM_DOCS:
        assert f"### `{enum.__name__}`" in md
        for m in enum:
            assert f"| {int(m)} | `{m.name}` |" in md
    assert set(ENUM_DOCS) >= {p.Node, p.RigState, p.PoseStatus, p.HeightStatus, p.StepStatus,
                              p.ScanCommand, p.ScanMode, p.NackReason, p.ProfileValid}
    for name, rules in p.FIELD_RULES.items():
        for k, rule in enumerate(rules, 1):
            assert f"| {name} | {k} | {rule} |" in md
    assert set(p.FIELD_RULES) == {c.NAME for c in CLASSES}
    # the enum values are in the field tables too, not only in the enumeration sections
    assert "RigState: 0 IDLE, 1 TRACKING, 2 SCANNING, 3 FAULT" in md
    assert "NackReason: 1 BAD_STATE, 2 OUT_OF_RANGE, 3 BUSY, 4 UNSUPPORTED" in md
    assert p.Heartbeat.__doc__.splitlines()[0].endswith(
        f"at {p.HEARTBEAT_HZ:g} Hz (at least every {1000 / p.HEARTBEAT_HZ:g} ms).")


def test_schema_byte_definition_and_sensitivity():
    pose_layout = [(f.name, f.wire_type) for f in p.Pose.FIELDS]
    assert p.Pose.SCHEMA == p.schema_byte("POSE", pose_layout)
    text = b"POSE " + b"".join(f"{f.c_type} {f.name} ".encode() for f in p.Pose.FIELDS)
    crc = p.crc32c(text)
    assert p.Pose.SCHEMA == crc.to_bytes(4, "little")[0] ^ crc.to_bytes(4, "little")[1] ^ (
        crc.to_bytes(4, "little")[2]) ^ crc.to_bytes(4, "little")[3]
    variants = [
        pose_layout[:-1] + [("height_status", "u16")],  # retyped
        [("x_c", t) if n == "x_c_mm" else (n, t) for n, t in pose_layout],  # renamed
        pose_layout[:3] + [pose_layout[4], pose_layout[3]] + pose_layout[5:],  # reordered
        pose_layout + [("y_a_mm", "f32")],  # field added
        pose_layout[:11],  # the version-1 layout
    ]
    for v in variants:
        assert p.schema_byte("POSE", v) != p.Pose.SCHEMA


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.NAME)
def test_other_schema_is_a_crc_error(cls):
    """A peer whose layout differs (same id, same length) is rejected, never misread."""
    payload = example(cls).pack()
    d = synced()
    for other in range(256):
        if other == cls.SCHEMA:
            continue
        assert d.feed(p.encode_raw(cls.MSG_ID, 1, payload, schema=other)) == []
    st_ = d.stats()
    assert st_.crc_errors == 255 and st_.frames_ok == 0 and st_.frame_errors == 255
    assert d.feed(p.encode_raw(cls.MSG_ID, 2, payload)) == [example(cls)]


# --------------------------------------------------------------------------------------------
# Decoder: resynchronisation, truncation, corruption, sequence numbers, chunking
# --------------------------------------------------------------------------------------------


@settings(max_examples=200, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.binary(max_size=120), any_message), min_size=1, max_size=8),
       st.binary(max_size=60))
def test_garbage_between_frames(items, trailing):
    stream = b"".join(g + p.encode(m, i) for i, (g, m) in enumerate(items)) + trailing
    d = p.Decoder()
    got = d.feed_frames(stream)
    assert len(got) == len(items)
    for i, (fr, (_, m)) in enumerate(zip(got, items, strict=True)):
        assert fr.seq == i and same(fr.msg, m)
    s = d.stats()
    assert s.frames_ok == len(items)
    # every garbage byte (except 0x00 delimiters) is discarded and accounted for, once the
    # garbage is terminated by a 0x00 (an unterminated tail may still be the start of a frame)
    garbage = sum(len(g) - g.count(0) for g, _ in items)
    done = trailing[: trailing.rfind(0) + 1]
    assert s.bytes_discarded == garbage + len(done) - done.count(0)
    d.feed(b"\x00")
    assert d.stats().bytes_discarded == garbage + len(trailing) - trailing.count(0)
    assert d.stats().frames_ok == len(items)


@settings(max_examples=60)
@given(any_message, seqs)
def test_truncation_never_yields_a_message(msg, seq):
    frame = p.encode(msg, seq)
    for k in range(len(frame) - 1):
        d = synced()
        assert d.feed(frame[:k] + b"\x00") == []
        assert d.feed(frame[:k]) == []  # still pending
        assert same(d.feed(frame)[0], msg)  # the next full frame resynchronises
        if k > 1:
            with pytest.raises(p.ProtocolError):
                p.decode(frame[:k])


def _no_flip_accepted(frame: bytes) -> None:
    for i in range(len(frame)):
        for bit in range(8):
            bad = bytearray(frame)
            bad[i] ^= 1 << bit
            for d in (p.Decoder(), synced()):  # fresh (unsynchronised) and synchronised
                assert d.feed(bytes(bad) + b"\x00") == [], (frame.hex(), i, bit)
                s = d.stats()
                assert s.frames_ok == 0 and s.bytes_discarded > 0


@settings(max_examples=25, derandomize=True, deadline=None)
@given(st.data())
def test_every_single_bit_flip_is_rejected(data):
    for cls in CLASSES:
        _no_flip_accepted(p.encode(data.draw(message_of(cls)), data.draw(seqs)))


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.NAME)
def test_every_single_bit_flip_is_rejected_examples(cls):
    for seq in (0, 0x00FF, 0xFFFF):
        _no_flip_accepted(p.encode(example(cls), seq))
    _no_flip_accepted(p.encode(p.Pose.lost(0, 0, 0), 0))  # many zero bytes: many COBS codes


def test_random_corruptions_1e5():
    """10**5 corrupted frames, each followed by a clean one: no false accept, no clean loss."""
    r = fuzz.run(10**5, seed=20240601)
    assert r.false_accepts == 0
    assert r.clean_lost == 0
    assert r.corrupted_rejected + r.corrupted_harmless == r.trials
    assert r.corrupted_rejected > 0.9 * r.trials
    s = r.stats
    assert s.frames_ok == r.trials + r.corrupted_harmless
    assert min(s.crc_errors, s.length_errors, s.unknown_ids, s.cobs_errors) > 0


def test_seq_gaps_wraparound_and_resets():
    def run(seq_list, cls=p.StepReq):
        d = synced()
        for s in seq_list:
            assert len(d.feed(p.encode(example(cls), s))) == 1
        return d.stats()

    s = run([65534, 65535, 0, 1])
    assert (s.seq_gaps, s.seq_resets) == (0, 0)
    s = run([65535, 2])  # 0 and 1 missing across the wrap
    assert (s.seq_gaps, s.seq_resets) == (2, 0)
    s = run([10, 10, 3, 4])  # repeat, then backwards
    assert (s.seq_gaps, s.seq_resets) == (0, 2)
    s = run([100, 100 + 0x7FFF])  # largest forward gap
    assert (s.seq_gaps, s.seq_resets) == (0x7FFE, 0)
    s = run([100, 100 + 0x8001])  # half-way round: treated as backwards
    assert (s.seq_gaps, s.seq_resets) == (0, 1)


@given(st.integers(0, 0xFFFF), st.lists(st.tuples(st.booleans(), st.integers(-50, 400)),
                                         max_size=40))
def test_seq_gaps_model(start, steps):
    """Two interleaved message ids with independent counters, compared to a simple model."""
    d = synced()
    cur = {True: start, False: (start * 7) & 0xFFFF}
    frames = [p.encode(example(p.Pose), cur[True]), p.encode(example(p.StepDone), cur[False])]
    gaps = resets = 0
    for which, step in steps:
        cur[which] = (cur[which] + step) & 0xFFFF
        if step >= 1:
            gaps += step - 1
        else:
            resets += 1
        frames.append(p.encode(example(p.Pose if which else p.StepDone), cur[which]))
    got = d.feed_frames(b"".join(frames))
    assert len(got) == len(frames)
    s = d.stats()
    assert (s.seq_gaps, s.seq_resets) == (gaps, resets)
    assert d.last_seq(p.Pose) == cur[True] and d.last_seq(p.StepDone) == cur[False]


def _stream() -> tuple[bytes, list[p.Message]]:
    msgs = [example(c) for c in CLASSES] + [p.Pose.lost(1, 2, 3)]
    enc = p.Encoder()
    return b"garbage\x00" + b"".join(enc.encode(m) for m in msgs) + b"\x17\x00", msgs


def test_chunked_feeding_split_at_every_position():
    stream, msgs = _stream()
    want = p.Decoder().feed(stream)
    assert len(want) == len(msgs) and all(same(a, b) for a, b in zip(want, msgs, strict=True))
    for i in range(len(stream) + 1):
        d = p.Decoder()
        got = d.feed(stream[:i]) + d.feed(stream[i:])
        assert len(got) == len(msgs) and all(same(a, b) for a, b in zip(got, msgs, strict=True))
    d = p.Decoder()
    got = [m for b in stream for m in d.feed(bytes([b]))]
    assert len(got) == len(msgs) and all(same(a, b) for a, b in zip(got, msgs, strict=True))
    ref = p.Decoder()
    ref.feed(stream)
    assert d.stats() == ref.stats()


@given(st.lists(st.integers(0, 80), max_size=40))
def test_chunked_feeding_random_chunks(cuts):
    stream, msgs = _stream()
    ref = p.Decoder()
    want = ref.feed_frames(stream)
    d = p.Decoder()
    got = []
    pos = 0
    for c in cuts:
        got += d.feed_frames(memoryview(stream)[pos : pos + c])
        pos += c
    got += d.feed_frames(bytearray(stream[pos:]))
    assert len(got) == len(want)
    assert all(a.seq == b.seq and same(a.msg, b.msg) for a, b in zip(got, want, strict=True))
    assert d.stats() == ref.stats()


def test_garbage_without_zeros_is_bounded():
    d = synced()
    rng = random.Random(5)
    total = 0
    for _ in range(2000):
        junk = bytes(rng.randrange(1, 256) for _ in range(rng.randrange(1, 100)))
        total += len(junk)
        assert d.feed(junk) == []
        assert len(d._pending) <= p.MAX_ENCODED_SIZE
    msg = example(p.Profile)
    assert d.feed(p.encode(msg, 9)) == [msg]
    s = d.stats()
    assert s.length_errors == 1 and s.bytes_discarded == total and s.frames_ok == 1
    with pytest.raises(ValueError):
        p.Decoder(max_frame_size=10)


def test_decoder_reset_and_stats_snapshot():
    d = p.Decoder()
    d.feed(p.encode(example(p.Nack), 1))
    snap = d.stats()
    with pytest.raises(AttributeError):
        snap.frames_ok = 5  # type: ignore[misc]
    d.feed(p.encode(example(p.Nack), 3))
    assert snap.frames_ok == 1 and d.stats().frames_ok == 2 and d.stats().seq_gaps == 1
    d.reset()
    assert d.stats() == p.DecoderStats() and d.last_seq(p.Nack) is None


# --------------------------------------------------------------------------------------------
# C header
# --------------------------------------------------------------------------------------------


def test_header_is_generated_from_the_protocol_definitions():
    assert HEADER.read_text() == c_header(), (
        "include/dozervision_protocol.h is stale; regenerate it with: python -c \"from "
        "dozervision.link.protocol_docs import c_header; print(c_header(), end='')\" "
        "> include/dozervision_protocol.h"
    )


@pytest.fixture(scope="module")
def c_prog(c_header_program) -> Path:
    """The C test program (conftest: sanitizers on; fails without a compiler in CI)."""
    return c_header_program


def _c(exe: Path, *args: str, lines: list[str] | None = None) -> list[str]:
    res = subprocess.run([str(exe), *args], input="".join(x + "\n" for x in lines or []),
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, (res.returncode, res.stderr)
    assert "runtime error" not in res.stderr and "Sanitizer" not in res.stderr, res.stderr
    return res.stdout.splitlines()


def test_c_sizes_ids_schema(c_prog):
    out = _c(c_prog, "info")
    assert out[0] == f"version {p.PROTOCOL_VERSION}"
    assert out[1] == f"crc_check {p.CRC32C_CHECK:08x} 1"
    assert out[2] == f"max {p.MAX_BODY_SIZE} {p.MAX_ENCODED_SIZE} {p.MAX_ENCODED_SIZE + 2}"
    assert out[3] == f"link {1000 / p.HEARTBEAT_HZ:.0f} {1000 * p.LINK_LOST_S:.0f}"
    rows = {r.name: r for r in p.message_table()}
    assert len(out) == 4 + len(rows)
    for line in out[4:]:
        name, mid, sizeof, psize, schema, wire = line.split()
        r = rows[name]
        assert (int(mid), int(sizeof), int(psize), int(schema), int(wire)) == (
            r.msg_id, r.payload_size, r.payload_size, r.schema, r.frame_size)


def test_c_crc_and_cobs_agree(c_prog):
    rng = random.Random(11)
    blobs = [b"123456789", b""] + [rng.randbytes(rng.randrange(1, 600)) for _ in range(200)]
    blobs += [bytes(rng.choice([0, 0, 1, 255]) for _ in range(rng.randrange(1, 600)))
              for _ in range(100)]
    crcs = _c(c_prog, "crc", lines=[b.hex() for b in blobs])
    assert [int(x, 16) for x in crcs] == [p.crc32c(b) for b in blobs]
    raws = [raw for raw, _ in COBS_VECTORS if raw] + [b for b in blobs if b]
    encs = _c(c_prog, "cobs", lines=[r.hex() for r in raws])
    assert encs == [p.cobs_encode(r).hex() for r in raws]


def _c_fields(msg: p.Message) -> str:
    out = []
    for f in msg.FIELDS:
        v = getattr(msg, f.name)
        out.append(struct.pack("<f", v)[::-1].hex() if f.wire_type == "f32" else str(int(v)))
    return " ".join(out)


def test_c_decodes_python_frames(c_prog):
    rng = random.Random(12)
    msgs = [example(c) for c in CLASSES] + [p.Pose.lost(5, 6, 7)]
    msgs += [fuzz.random_message(rng) for _ in range(300)]
    frames = [(m, rng.getrandbits(16)) for m in msgs]
    out = _c(c_prog, "decode", lines=[p.encode(m, s).hex() for m, s in frames])
    assert out == [f"{m.MSG_ID} {s} {_c_fields(m)}" for m, s in frames]


_C_CODES = {p.CobsError: -1, p.LengthError: -2, p.UnknownIdError: -3, p.CrcError: -4,
            p.FieldError: -5}


def test_c_rejects_like_python(c_prog):
    rng = random.Random(13)
    bad = []
    for _ in range(3000):
        frame = fuzz.corrupt(p.encode(fuzz.random_message(rng), rng.getrandbits(16)), rng)
        if frame.strip(b"\x00"):
            bad.append(frame)  # oversize ones too: PC1's buffers are DV_MAX_* bytes
    n_oversize = sum(len(f.strip(b"\x00")) > p.MAX_ENCODED_SIZE for f in bad)
    # and garbage: runs of non-zero bytes from 1 byte to three times the longest frame
    bad += [bytes(rng.randrange(1, 256) for _ in range(rng.randint(1, 3 * p.MAX_ENCODED_SIZE)))
            for _ in range(500)]
    out = _c(c_prog, "decode", lines=[b.hex() for b in bad])
    n_rejected = 0
    for frame, line in zip(bad, out, strict=True):
        try:
            fr = p.decode(frame)
        except p.ProtocolError as e:
            assert line == f"ERR {_C_CODES[type(e)]}", frame.hex()
            n_rejected += 1
        else:  # a harmless corruption (e.g. an extra 0x00 at the edge)
            assert line == f"{fr.msg.MSG_ID} {fr.seq} {_c_fields(fr.msg)}"
    assert n_rejected > 2500
    assert n_oversize > 20 and sum(len(b) > p.MAX_ENCODED_SIZE for b in bad) > 300


def _rule_number(msg: p.Message) -> int:
    reason = p.field_error(msg)
    return 0 if reason is None else p.FIELD_RULES[msg.NAME].index(reason) + 1


def _near_valid(rng: random.Random) -> p.Message:
    """A valid message with one field replaced by a value that is often invalid: the edges of
    the field checks (NaN, infinities, range ends, unknown enum values, stray mask bits)."""
    msg = fuzz.random_message(rng)
    f = rng.choice(msg.FIELDS)
    if f.wire_type == "f32":
        v: float | int = rng.choice([math.nan, math.inf, -math.inf, 180.0, -180.0, 180.00002,
                                     90.0, -90.00001, 0.0, 1e30, -5.5])
    elif f.enum == "ProfileValid":
        v = int(msg.valid_mask) ^ (1 << rng.randrange(32))
    else:
        lo, hi = _INT_RANGES[f.wire_type]
        v = rng.choice([lo, hi, lo + 1, hi - 1, 0, 1, -1, 2, 3, 4, 5, 6, 7, 8, 255, 65535,
                        65536]) if rng.random() < 0.8 else rng.randint(lo, hi)
        v = min(max(v, lo), hi)
    return replace(msg, **{f.name: v})


def test_c_field_checks_break_the_same_rule_as_python(c_prog):
    """dv_check_<name> of the header returns the number of the same FIELD_RULES rule."""
    rng = random.Random(14)
    msgs = [example(c) for c in CLASSES] + [_near_valid(rng) for _ in range(6000)]
    msgs += [type(m).unpack(rng.randbytes(type(m).PAYLOAD_SIZE)) for m in msgs[:2000]]
    out = _c(c_prog, "check", lines=[f"{m.MSG_ID} {m.pack().hex()}" for m in msgs])
    want = [_rule_number(m) for m in msgs]
    assert [int(x) for x in out] == want
    broken = collections.Counter((m.NAME, r) for m, r in zip(msgs, want, strict=True) if r)
    every_rule = {(n, k) for n, rules in p.FIELD_RULES.items() for k in range(1, len(rules) + 1)}
    assert set(broken) == every_rule  # every rule of every message was exercised
    assert 0.2 < sum(r == 0 for r in want) / len(want) < 0.8


def _recorded_stream(rng: random.Random) -> bytes:
    """Frames of every message type as a link would record them: valid ones, ones that pass
    the CRC but break a field check, corrupted ones, noise, an over-long run and garbage."""
    enc = p.Encoder(first_seq=0xFFF0)
    parts = [b"\x13\x37\xff"]  # mid-frame start: dropped up to the first 0x00
    for k in range(1500):
        r = rng.random()
        if r < 0.55:
            msg = fuzz.random_message(rng) if k >= len(CLASSES) else example(CLASSES[k])
            parts.append(enc.encode(msg))
        elif r < 0.8:
            msg = _near_valid(rng)
            parts.append(p.encode(msg, enc.next_seq(type(msg))))
        elif r < 0.95:
            parts.append(fuzz.corrupt(enc.encode(fuzz.random_message(rng)), rng))
        elif r < 0.98:
            parts.append(bytes(rng.randrange(1, 256) for _ in range(rng.randint(1, 40))))
        else:
            parts.append(b"\x00" + bytes(rng.randrange(1, 256) for _ in range(100)) + b"\x00")
    return b"".join(parts) + b"\x00"


def _python_verdicts(stream: bytes) -> tuple[list[str], p.DecoderStats]:
    """The validating Decoder's verdict on each frame of ``stream``, fed one frame at a time,
    in the C program's output format."""
    d = p.Decoder(validate=True)
    d.feed(stream[: stream.index(0) + 1])
    codes = [("cobs_errors", -1), ("length_errors", -2), ("unknown_ids", -3),
             ("crc_errors", -4), ("invalid_fields", -5)]
    out = []
    for chunk in stream[stream.index(0) + 1:].split(b"\x00")[:-1]:
        if not chunk:
            continue
        before = d.stats()
        got = d.feed_frames(chunk + b"\x00")
        after = d.stats()
        if got:
            (fr,) = got
            out.append(f"OK {fr.msg.MSG_ID} {fr.seq} {_c_fields(fr.msg)}")
            continue
        (code,) = [c for name, c in codes if getattr(after, name) != getattr(before, name)]
        rule = 0
        if code == -5:
            body = p.cobs_decode(chunk)
            cls = p.MESSAGES[body[0]]
            rule = _rule_number(cls.unpack(body[p.HEADER_SIZE:-p.CRC_SIZE]))
        out.append(f"ERR {code} {rule}")
    return out, d.stats()


def test_c_receiver_agrees_with_python_frame_by_frame(c_prog, tmp_path):
    """A C receiver built on the header (COBS, length, CRC and the field checks) decodes a
    recorded stream of every message type exactly as the link's validating Decoder does."""
    stream = _recorded_stream(random.Random(15))
    path = tmp_path / "stream.bin"
    path.write_bytes(stream)
    out = _c(c_prog, "stream", str(path))
    want, stats = _python_verdicts(stream)
    assert out[:-1] == want
    assert out[-1] == (f"TOTAL {stats.frames_ok} {stats.cobs_errors} {stats.length_errors} "
                       f"{stats.unknown_ids} {stats.crc_errors} {stats.invalid_fields}")
    kinds = collections.Counter(line.split()[0] + line.split()[1] for line in want)
    assert all(kinds[f"OK{c.MSG_ID}"] > 20 for c in CLASSES)  # every message type accepted
    assert all(kinds[f"ERR{c}"] > 0 for c in (-1, -2, -3, -4, -5))  # every kind of rejection
    ref = p.Decoder(validate=True)
    ref.feed(stream)  # in one piece: the same counters
    assert ref.stats() == stats


def test_c_encodes_step_done(c_prog):
    for seq, scan, idx, status, pos in [(9, 3, 4, 0, -5), (65535, 0, 0, 3, 2**31 - 1),
                                        (0, 65535, 275, 1, -(2**31))]:
        (line,) = _c(c_prog, "encode_step_done", *map(str, (seq, scan, idx, status, pos)))
        assert line == p.encode(p.StepDone(scan, idx, status, pos), seq).hex()
        assert p.decode(bytes.fromhex(line)) == (p.StepDone(scan, idx, status, pos), seq)


# --------------------------------------------------------------------------------------------
# Field validation (Decoder(validate=True), field_error) and the CRC's guarantees
# --------------------------------------------------------------------------------------------

_finite = st.floats(-1e6, 1e6, width=32)


def _valid_pose() -> st.SearchStrategy[p.Message]:
    ints = (st.integers(0, 2**64 - 1), st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1))
    heights = st.tuples(st.just(math.nan), st.just(math.nan), st.just(math.nan),
                        st.just(p.HeightStatus.UNKNOWN)) | st.tuples(
        _finite, _finite, st.floats(-90, 90, width=32),
        st.sampled_from([p.HeightStatus.ASSUMED, p.HeightStatus.MEASURED]))
    tracked = st.builds(
        lambda *a: p.Pose(*a[:-1], *a[-1]), *ints, _finite, _finite, _finite, _finite,
        st.floats(-180, 180, width=32), _finite | st.just(math.nan), _finite,
        st.sampled_from([p.PoseStatus.TRACKED, p.PoseStatus.REACQUIRED]), heights)
    return tracked | st.builds(p.Pose.lost, *ints)


def _valid_profile() -> st.SearchStrategy[p.Message]:
    names = p.PROFILE_VARIABLES

    def build(f: int, t: int, hs: tuple, why: tuple) -> p.Message:
        known = {n: h for n, h in zip(names, hs, strict=True) if h is not None}
        return p.Profile.from_heights(
            f, t, **known, sparse=[n for n, w in zip(names, why, strict=True)
                                   if w == 1 and n not in known],
            past_edge=[n for n, w in zip(names, why, strict=True) if w == 2 and n not in known])

    return st.builds(build, st.integers(0, 2**32 - 1), st.integers(0, 2**64 - 1),
                     st.tuples(*[_finite | st.none() for _ in names]),
                     st.tuples(*[st.integers(0, 2) for _ in names]))


u8, u16, u32 = st.integers(0, 0xFF), st.integers(0, 0xFFFF), st.integers(0, 2**32 - 1)
i32 = st.integers(-(2**31), 2**31 - 1)


def _valid_hw_start() -> st.SearchStrategy[p.Message]:
    def build(sid, pos, dark, frames, coarse, c_step, f_step, period, exp_frac):
        return p.ScanCtrl.hw_trigger_start(
            sid, start_position_usteps=pos, dark_frames=dark, frames=frames,
            coarse_frames=min(coarse, frames), coarse_step_usteps=c_step,
            fine_step_usteps=f_step, frame_period_ms=period,
            exposure_us=max(1, int(exp_frac * (1000 * period - 1))))

    return st.builds(build, u16, i32, u8, st.integers(1, 0xFFFF - 255), u16,
                     st.integers(1, 255), st.integers(1, 255), st.integers(1, 0xFFFF),
                     st.floats(0, 1))


valid_message = st.one_of(
    st.builds(p.Heartbeat, st.just(2), st.just(p.Node.PC1), st.sampled_from(list(p.RigState)),
              u32, u32, u32, u32, i32, st.integers(-1, 0xFFFF)),
    st.builds(p.Heartbeat, st.just(2), st.just(p.Node.PC2), st.sampled_from(list(p.RigState)),
              u32, u32, u32, u32),
    _valid_pose(), _valid_profile(), st.builds(p.StepReq, u16, u16, i32),
    st.builds(p.StepDone, u16, u16, st.sampled_from(list(p.StepStatus)), i32),
    st.builds(p.ScanCtrl, u16, st.sampled_from(list(p.ScanCommand))), _valid_hw_start(),
    st.builds(p.Nack, st.sampled_from(sorted(p.MESSAGES)), u16,
              st.sampled_from(list(p.NackReason))),
)


@settings(max_examples=300)
@given(valid_message, seqs)
def test_valid_messages_pass_validation(msg, seq):
    assert p.field_error(msg) is None
    assert same(p.decode(p.encode(msg, seq), validate=True).msg, msg)


@settings(max_examples=300)
@given(any_message, seqs)
def test_validating_decoder_rejects_exactly_what_field_error_rejects(msg, seq):
    frame = p.encode(msg, seq)
    d = p.Decoder(validate=True)
    got = d.feed_frames(b"\x00" + frame)
    s = d.stats()
    if p.field_error(msg) is None:
        assert len(got) == 1 and same(got[0].msg, msg) and s.invalid_fields == 0
    else:
        assert got == [] and s.invalid_fields == 1 and s.frames_ok == 0
        assert s.frame_errors == 1 and s.bytes_discarded == len(frame) - 2
        assert d.last_seq(type(msg)) is None  # an impossible frame's seq is not trusted
        with pytest.raises(p.FieldError, match=msg.NAME):
            p.decode(frame, validate=True)
        assert len(p.Decoder().feed(b"\x00" + frame)) == 1  # the plain decoder delivers it


_POSE = (0, 0, 0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0)
_HW = dict(start_position_usteps=0, frames=275, coarse_frames=60, coarse_step_usteps=2,
           fine_step_usteps=1, frame_period_ms=62, exposure_us=5000)


@pytest.mark.parametrize(("msg", "rule"), [
    (p.Heartbeat(2, 3, 0, 0, 0, 0, 0), ("HEARTBEAT", 1)),
    (p.Heartbeat(2, 1, 4, 0, 0, 0, 0), ("HEARTBEAT", 2)),
    (p.Heartbeat(2, 1, 0, 0, 0, 0, 0, 5, -2), ("HEARTBEAT", 3)),
    (p.Heartbeat(2, 1, 0, 0, 0, 0, 0, 5, 65536), ("HEARTBEAT", 3)),
    (p.Heartbeat(2, 2, 0, 0, 0, 0, 0, 5, -1), ("HEARTBEAT", 4)),
    (p.Pose(*_POSE, 3), ("POSE", 1)),
    (p.Pose(0, 0, 0, math.nan, *_POSE[4:], 0), ("POSE", 2)),
    (p.Pose(*_POSE[:9], math.inf, 1), ("POSE", 2)),
    (p.Pose(*_POSE[:7], 180.5, 6, 7, 1), ("POSE", 3)),
    (p.Pose(*_POSE[:7], math.nan, 6, 7, 1), ("POSE", 3)),
    (p.Pose(*_POSE[:8], -math.inf, 7, 0), ("POSE", 4)),
    (p.Pose(*_POSE, 0, 190.0, 190.0, 0.0, 3), ("POSE", 5)),
    (p.Pose(*_POSE, 0, 190.0, math.nan, math.nan, 0), ("POSE", 6)),
    (p.Pose(*_POSE, 0, 190.0, math.nan, 0.0, 2), ("POSE", 7)),
    (p.Pose(*_POSE, 0, 190.0, 180.0, 90.5, 1), ("POSE", 7)),
    (p.Pose(*_POSE, p.PoseStatus.LOST), ("POSE", 8)),
    (replace(p.Pose.lost(0, 0, 0), height_status=p.HeightStatus.ASSUMED), ("POSE", 8)),
    (replace(p.Pose.lost(0, 0, 0), pitch_deg=0.0), ("POSE", 8)),
    (p.Profile(0, 0, *([1.0] * 7), 0x80 | 0x7F), ("PROFILE", 1)),
    (p.Profile(0, 0, *([1.0] * 7), 1 << 23), ("PROFILE", 1)),
    (p.Profile(0, 0, *([1.0] * 6), math.nan, 0x3F | 1 << 14 | 1 << 22), ("PROFILE", 2)),
    (p.Profile(0, 0, *([1.0] * 7), 0x7F | 1 << 8), ("PROFILE", 2)),
    (p.Profile(0, 0, math.inf, *([1.0] * 6), 0x7F), ("PROFILE", 3)),
    (p.Profile(0, 0, *([1.0] * 7), 0x7E), ("PROFILE", 4)),
    (p.StepDone(0, 0, 4, 0), ("STEP_DONE", 1)),
    (p.ScanCtrl(0, 0), ("SCAN_CTRL", 1)),
    (p.ScanCtrl(0, 1, 2), ("SCAN_CTRL", 2)),
    (p.ScanCtrl(0, 2, 1), ("SCAN_CTRL", 3)),
    (p.ScanCtrl(0, 1, 0, 0, 0, 275), ("SCAN_CTRL", 3)),
    (replace(p.ScanCtrl.hw_trigger_start(0, **_HW), command=p.ScanCommand.END), ("SCAN_CTRL", 3)),
    (p.ScanCtrl.hw_trigger_start(0, **{**_HW, "frames": 0, "coarse_frames": 0}),
     ("SCAN_CTRL", 4)),
    (p.ScanCtrl.hw_trigger_start(0, **{**_HW, "coarse_frames": 276}), ("SCAN_CTRL", 4)),
    (p.ScanCtrl.hw_trigger_start(0, **{**_HW, "fine_step_usteps": 0}), ("SCAN_CTRL", 4)),
    (p.ScanCtrl.hw_trigger_start(0, **{**_HW, "exposure_us": 62000}), ("SCAN_CTRL", 4)),
    (p.ScanCtrl.hw_trigger_start(0, **{**_HW, "frames": 65535, "dark_frames": 2}),
     ("SCAN_CTRL", 4)),
    (p.Nack(0x55, 0, 1), ("NACK", 1)),
    (p.Nack(4, 0, 0), ("NACK", 2)),
])
def test_field_error_rules(msg, rule):
    name, k = rule
    assert msg.NAME == name and p.field_error(msg) == p.FIELD_RULES[name][k - 1]
    d = p.Decoder(validate=True)
    assert d.feed(b"\x00" + p.encode(msg, 0)) == [] and d.stats().invalid_fields == 1
    with pytest.raises(p.FieldError, match=re.escape(p.FIELD_RULES[name][k - 1])):
        p.decode(p.encode(msg, 0), validate=True)


def test_field_rules_accept_their_edges():
    assert p.field_error(p.Pose(*_POSE[:8], math.nan, 7.0, 0)) is None  # v_b unknown
    for heading in (-180.0, 180.0):
        assert p.field_error(p.Pose(*_POSE[:7], heading, 6.0, 7.0, 0)) is None
    for pitch in (-90.0, 90.0):
        assert p.field_error(p.Pose(*_POSE, 0, 190.0, 180.0, pitch, 2)) is None
    assert p.field_error(p.ScanCtrl.hw_trigger_start(0, **{**_HW, "exposure_us": 61999})) is None
    assert p.field_error(p.ScanCtrl.hw_trigger_start(
        0, **{**_HW, "frames": 65535, "dark_frames": 1})) is None
    assert p.field_error(p.Profile.from_heights(0, 0)) is None  # nothing known, no reason
    assert p.field_error(p.Heartbeat(2, 1, 0, 0, 0, 0, 0, -7, 65535)) is None


def _reframe(body: bytes) -> bytes:
    return b"\x00" + p.cobs_encode(body) + b"\x00"


def _flip(body: bytes, bits: list[int]) -> bytes:
    x = int.from_bytes(body, "little")
    for b in bits:
        x ^= 1 << b
    return x.to_bytes(len(body), "little")


@settings(max_examples=400)
@given(valid_message, seqs, st.data())
def test_body_errors_the_crc_always_detects(msg, seq, data):
    """1-5 flipped bits (Hamming distance 6) or one burst of <= 32 bits anywhere in
    msg_id..crc32: never accepted."""
    body = p.cobs_decode(p.encode(msg, seq)[1:-1])
    n = 8 * len(body)
    if data.draw(st.booleans()):
        bits = data.draw(st.lists(st.integers(0, n - 1), min_size=1, max_size=5, unique=True))
    else:
        length = data.draw(st.integers(1, 32))
        start = data.draw(st.integers(0, n - length))
        inner = data.draw(st.lists(st.integers(start + 1, start + max(1, length - 2)),
                                   max_size=30, unique=True)) if length > 2 else []
        bits = sorted({start, start + length - 1, *inner})
    for validate in (False, True):
        d = synced()
        d.validate = validate
        assert d.feed(_reframe(_flip(body, bits))) == [], (body.hex(), bits)
        assert d.stats().frames_ok == 0


@settings(max_examples=200)
@given(st.binary(max_size=600), st.booleans())
def test_arbitrary_bytes_never_crash(data, validate):
    d = p.Decoder(validate=validate)
    got = d.feed_frames(data) + d.feed_frames(b"\x00")
    s = d.stats()
    assert s.frames_ok == len(got)
    assert all(validate is False or p.field_error(f.msg) is None for f in got)
    assert s.frames_ok + s.frame_errors <= data.count(0) + 1
