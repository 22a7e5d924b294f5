"""Texts generated from the protocol definitions of :mod:`dozervision.link.protocol`.

* :func:`c_header`: ``include/dozervision_protocol.h`` for PC1's C code (packed payload structs,
  message ids, sizes and schema bytes, the enums, CRC-32C, COBS, frame helpers and the field
  checks). A test checks that the committed header is this function's output, byte for byte.
* :func:`message_table_markdown`: the generated part of docs/wire-protocol.md (every message's
  bytes, every enumeration's values, every field check; a test keeps the page's copy identical).

Nothing here is needed to encode or decode a frame; the wire format itself is in
:mod:`~dozervision.link.protocol`.
"""

from __future__ import annotations

from enum import IntEnum, IntFlag

from dozervision.link import protocol as p

__all__ = ["ENUM_DOCS", "c_header", "message_table_markdown"]

# --------------------------------------------------------------------------------------------
# Markdown (docs/wire-protocol.md)
# --------------------------------------------------------------------------------------------

_H = p.PROFILE_VARIABLES


def _profile_meanings() -> dict[str, str]:
    out = {}
    for k, name in enumerate(_H):
        out[p.ProfileValid(1 << k).name] = f"bit {k}: `{name}` known (a number)"
    for k, name in enumerate(_H):
        out[p.ProfileValid(1 << (k + p.PROFILE_SPARSE_SHIFT)).name] = (
            f"bit {k + p.PROFILE_SPARSE_SHIFT}: `{name}` unknown (NaN): too little of its area "
            "has a height")
    for k, name in enumerate(_H):
        out[p.ProfileValid(1 << (k + p.PROFILE_PAST_EDGE_SHIFT)).name] = (
            f"bit {k + p.PROFILE_PAST_EDGE_SHIFT}: `{name}` unknown (NaN): its area lies past "
            "the removal edge")
    return out


#: Each enumeration of the wire: (where it is used, what each member means).
ENUM_DOCS: dict[type[IntEnum] | type[IntFlag], tuple[str, dict[str, str]]] = {
    p.Node: ("HEARTBEAT `sender`: who sent the heartbeat.", {
        "PC1": "the real-time control computer",
        "PC2": "the vision computer",
    }),
    p.RigState: ("HEARTBEAT `state`: the sender's state.", {
        "IDLE": "neither tracking nor scanning",
        "TRACKING": "poses are flowing (PC1: a POSE arrived within the last second)",
        "SCANNING": "between a scan's SCAN_CTRL START and its END or ABORT",
        "FAULT": "the sender is in a fault state (PC1: the stepper failed)",
    }),
    p.PoseStatus: ("POSE `status`: how the pose was found.", {
        "TRACKED": "both targets found, continuing the previous track",
        "REACQUIRED": "both targets found again after a loss, or for the first time; "
                      "`v_b_mm_s` is NaN when there is no previous frame to difference with",
        "LOST": "targets not found; every float of the POSE is NaN, `height_status` 0",
    }),
    p.HeightStatus: ("POSE `height_status`: where `z_c_mm`, `z_b_mm` and `pitch_deg` come "
                     "from.", {
        "UNKNOWN": "not given: the two heights and the pitch are NaN",
        "ASSUMED": "the rig's configured target heights, and the pitch they imply",
        "MEASURED": "measured in this frame",
    }),
    p.StepStatus: ("STEP_DONE `status`: PC1's answer to a STEP_REQ, or its report of a "
                   "triggered frame.", {
        "OK": "moved to the target position (HW_TRIGGER: the frame was triggered at "
              "`actual_position_usteps`)",
        "DUPLICATE": "same (scan_id, frame_index) as the last completed request; not moved "
                     "again",
        "OUT_OF_SEQ": "frame_index is not the next one of the scan; not moved",
        "FAULT": "the stepper could not reach the target (HW_TRIGGER: the scan stops there)",
    }),
    p.ScanCommand: ("SCAN_CTRL `command`.", {
        "START": "a scan begins (state SCANNING), stepped as `mode` says",
        "END": "the scan is complete",
        "ABORT": "the scan is abandoned (HW_TRIGGER: no further step or trigger)",
        "LASER_ON": "switch the laser on",
        "LASER_OFF": "switch the laser off",
    }),
    p.ScanMode: ("SCAN_CTRL `mode`: how a scan's frames are stepped (START only; 0 in every "
                 "other command).", {
        "STEPPED": "PC2 asks for every step with a STEP_REQ and triggers the camera itself",
        "HW_TRIGGER": "PC1 steps through the schedule in the START and pulses the camera's "
                      "trigger line for each frame, reporting each with a STEP_DONE",
    }),
    p.NackReason: ("NACK `reason`: why a valid, received message was refused.", {
        "BAD_STATE": "not allowed in the receiver's current state (a STEP_REQ during a "
                     "HW_TRIGGER scan)",
        "OUT_OF_RANGE": "a field value is outside the allowed range (a step target farther "
                        "than a scan step; a schedule PC1 cannot run)",
        "BUSY": "the receiver is still executing a previous request (PC2 waits and sends the "
                "request again)",
        "UNSUPPORTED": "a valid frame, but the receiver does not handle this message or value "
                       "(e.g. HW_TRIGGER without a trigger line)",
    }),
    p.ProfileValid: ("PROFILE `valid_mask` (u32): three bits per variable, at most one of them "
                     "set: known, or why it is unknown; none set: unknown (no height map "
                     "covers it). Only a variable whose known bit is set has a number; the "
                     "others are NaN.", _profile_meanings()),
}


def _enum_values(enum: type[IntEnum]) -> str:
    """The members as ``0 IDLE, 1 TRACKING, ...``."""
    return ", ".join(f"{int(m)} {m.name}" for m in enum)


def _accepted(f: p.FieldInfo) -> str:
    """The 'accepted' column of a field: its enum's values, and the field's own rule."""
    enums = {e.__name__: e for e in ENUM_DOCS}
    parts = []
    if f.enum and not issubclass(enums[f.enum], IntFlag):
        parts.append(f"{f.enum}: {_enum_values(enums[f.enum])}")  # type: ignore[arg-type]
    elif f.enum and not f.accept:
        parts.append(f"{f.enum} bits")
    if f.accept:
        parts.append(f.accept)
    return "; ".join(parts) or "any"


def _message_section(rows: list[p.MessageInfo], baud: int) -> list[str]:
    lines = [
        f"Frame: `0x00 | COBS(msg_id u8 | seq u16 | payload | crc32) | 0x00`, little-endian, "
        f"CRC-32C over the schema byte then msg_id, seq and payload; protocol version "
        f"{p.PROTOCOL_VERSION}; rates at {baud} baud 8N1.",
        "",
        "| id | message | direction | payload B | wire B | max rate Hz | schema |",
        "|---:|---|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| 0x{r.msg_id:02X} | {r.name} | {r.direction} | {r.payload_size} | "
            f"{r.frame_size} | {r.max_rate_hz:.0f} | 0x{r.schema:02X} |"
        )
    for r in rows:
        lines += ["", f"**{r.name}** (0x{r.msg_id:02X}): {(r.cls.__doc__ or '').splitlines()[0]}",
                  "", "| offset | field | type | unit | meaning | accepted |",
                  "|---:|---|---|---|---|---|"]
        for f in r.fields:
            lines.append(f"| {f.offset} | `{f.name}` | {f.wire_type} | {f.unit or '-'} | "
                         f"{f.doc} | {_accepted(f)} |")
    return lines


def _enum_section() -> list[str]:
    lines = ["", "## Enumerations", "",
             "Every enum field holds one of its members; a receiver rejects any other value "
             "([field checks](#field-checks)). The C header has them as `DV_<ENUM>_<MEMBER>`, "
             "e.g. `DV_STEP_STATUS_DUPLICATE`."]
    for enum, (used, meanings) in ENUM_DOCS.items():
        missing = {m.name for m in enum} ^ set(meanings)
        if missing:
            raise AssertionError(f"{enum.__name__}: meanings do not match the members: {missing}")
        lines += ["", f"### `{enum.__name__}`", "", used, "",
                  "| value | name | meaning |", "|---:|---|---|"]
        lines += [f"| {int(m)} | `{m.name}` | {meanings[m.name]} |" for m in enum]
    return lines


def _checks_section() -> list[str]:
    lines = ["", "## Field checks", "",
             "A receiver rejects a frame that passes the CRC but breaks one of these rules (the "
             "rules number 1, 2, ... per message, as the C header's `dv_check_<name>` functions "
             "return them), and counts it; PC2 counts them as `invalid_fields` and ignores their "
             "sequence number. PC2 applies every rule to what it receives and checks what it "
             "sends against them; PC1 must apply the same (the header's `dv_field_check`).", "",
             "| message | rule | rejected when |", "|---|---:|---|"]
    for _, cls in sorted(p.MESSAGES.items()):
        rules = p.FIELD_RULES[cls.NAME]
        if not rules:
            lines.append(f"| {cls.NAME} | - | never: every value is possible; PC1's own rules "
                         "(the next frame index of the scan, the step's range) protect it |")
        for k, rule in enumerate(rules, 1):
            lines.append(f"| {cls.NAME} | {k} | {rule} |")
    return lines


def message_table_markdown(baud: int = p.BAUD) -> str:
    """The generated part of the wire-protocol page: the message tables (a summary, then one
    field table per message with the values accepted), the enumerations and the field checks."""
    rows = p.message_table(baud)
    lines = _message_section(rows, baud) + _enum_section() + _checks_section()
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------
# C header for PC1
# --------------------------------------------------------------------------------------------

_C_CRC_AND_COBS = r"""
/* ---- CRC-32C (Castagnoli): poly 0x1EDC6F41 reflected (0x82F63B78), init and xorout
 * 0xFFFFFFFF ---- */

/* CRC-32C of data[0..len), continuing from the finished CRC crc (0 to start):
 * dv_crc32c_update(dv_crc32c_update(0, a, n), b, m) is the CRC of a then b. */
static inline uint32_t dv_crc32c_update(uint32_t crc, const uint8_t *data, size_t len)
{
    crc = ~crc;
    while (len--)
        crc = (crc >> 8) ^ dv_crc32c_table[(crc ^ *data++) & 0xFFu];
    return ~crc;
}

/* CRC-32C of data[0..len); dv_crc32c((const uint8_t *)"123456789", 9) == DV_CRC32C_CHECK. */
static inline uint32_t dv_crc32c(const uint8_t *data, size_t len)
{
    return dv_crc32c_update(0, data, len);
}

/* The CRC of a frame: CRC-32C over the schema byte, then body[0..len) (msg_id, seq, payload,
 * without the CRC). */
static inline uint32_t dv_frame_crc(uint8_t schema, const uint8_t *body, size_t len)
{
    return dv_crc32c_update(dv_crc32c_update(0, &schema, 1), body, len);
}

/* ---- COBS ---- */

/* Decode one frame in[0..in_len) WITHOUT its 0x00 delimiters into out[0..out_cap).
 * Returns DV_OK and sets *out_len, or DV_ERR_COBS (empty input, a 0x00 inside, a code byte
 * pointing past the end) or DV_ERR_LENGTH (out too small). */
static inline int dv_cobs_decode(const uint8_t *in, size_t in_len, uint8_t *out, size_t out_cap,
                                 size_t *out_len)
{
    size_t i = 0, o = 0, k;
    if (in_len == 0) return DV_ERR_COBS;
    while (i < in_len) {
        uint8_t code = in[i];
        if (code == 0 || (size_t)code > in_len - i) return DV_ERR_COBS;
        for (k = 1; k < code; k++) {
            if (in[i + k] == 0) return DV_ERR_COBS;
            if (o >= out_cap) return DV_ERR_LENGTH;
            out[o++] = in[i + k];
        }
        i += code;
        if (code != 0xFFu && i < in_len) {
            if (o >= out_cap) return DV_ERR_LENGTH;
            out[o++] = 0;
        }
    }
    *out_len = o;
    return DV_OK;
}

/* COBS-encode in[0..len) into out[0..out_cap) (no delimiters). Returns the encoded length, or
 * 0 if out is too small (cobs needs at most len + 1 + len / 254 bytes). */
static inline size_t dv_cobs_encode(const uint8_t *in, size_t len, uint8_t *out, size_t out_cap)
{
    size_t code_pos = 0, o = 1, i;
    uint8_t code = 1;
    if (out_cap == 0) return 0;
    for (i = 0; i < len; i++) {
        if (in[i] != 0) {
            if (o >= out_cap) return 0;
            out[o++] = in[i];
            code++;
        }
        if (in[i] == 0 || code == 0xFFu) {
            out[code_pos] = code;
            code = 1;
            if (in[i] != 0 && i + 1 == len) return o; /* ended with a full 254-byte block */
            if (o >= out_cap) return 0;
            code_pos = o++;
        }
    }
    out[code_pos] = code;
    return o;
}

/* ---- Frames ---- */

/* Check a COBS-decoded frame body (msg_id | seq | payload | crc32): DV_OK, DV_ERR_LENGTH,
 * DV_ERR_UNKNOWN_ID or DV_ERR_CRC. On DV_OK the payload is body + DV_HEADER_SIZE; its fields
 * still need dv_field_check. */
static inline int dv_frame_check(const uint8_t *body, size_t len)
{
    int psize;
    uint32_t crc;
    if (len == 0) return DV_ERR_LENGTH;
    psize = dv_payload_size(body[0]);
    if (psize < 0) return DV_ERR_UNKNOWN_ID;
    if (len != (size_t)psize + DV_HEADER_SIZE + DV_CRC_SIZE) return DV_ERR_LENGTH;
    crc = dv_frame_crc((uint8_t)dv_schema_byte(body[0]), body, len - DV_CRC_SIZE);
    if (crc != ((uint32_t)body[len - 4] | (uint32_t)body[len - 3] << 8
                | (uint32_t)body[len - 2] << 16 | (uint32_t)body[len - 1] << 24))
        return DV_ERR_CRC;
    return DV_OK;
}

/* Sequence number of a checked frame body. */
static inline uint16_t dv_frame_seq(const uint8_t *body)
{
    return (uint16_t)(body[1] | (body[2] << 8));
}

/* Build the wire frame 0x00 | COBS(msg_id | seq | payload | crc32) | 0x00 into out.
 * payload_len must be the message's payload size. Returns the number of bytes written, or 0
 * (unknown id, wrong payload_len, out too small: DV_MAX_WIRE_SIZE always suffices). */
static inline size_t dv_encode_frame(uint8_t msg_id, uint16_t seq, const void *payload,
                                     size_t payload_len, uint8_t *out, size_t out_cap)
{
    uint8_t body[DV_MAX_BODY_SIZE];
    int psize = dv_payload_size(msg_id);
    uint32_t crc;
    size_t n, k;
    if (psize < 0 || (size_t)psize != payload_len || out_cap < 2) return 0;
    body[0] = msg_id;
    body[1] = (uint8_t)(seq & 0xFFu);
    body[2] = (uint8_t)(seq >> 8);
    memcpy(body + DV_HEADER_SIZE, payload, payload_len);
    crc = dv_frame_crc((uint8_t)dv_schema_byte(msg_id), body, DV_HEADER_SIZE + payload_len);
    for (k = 0; k < DV_CRC_SIZE; k++)
        body[DV_HEADER_SIZE + payload_len + k] = (uint8_t)(crc >> (8 * k));
    out[0] = 0;
    n = dv_cobs_encode(body, payload_len + DV_HEADER_SIZE + DV_CRC_SIZE, out + 1, out_cap - 2);
    if (n == 0) return 0;
    out[n + 1] = 0;
    return n + 2;
}
"""

_C_FIELD_CHECKS = r"""
/* ---- Field checks (docs/wire-protocol.md, "Field checks") ----
 * dv_check_<name>(m) returns 0 if the payload is valid, else the number of the rule it breaks
 * (1, 2, ... in the order of the page's table). Floats are tested by their bits, so the checks
 * also hold under -ffast-math. */

static inline uint32_t dv_f32_bits(float f)
{
    uint32_t u;
    memcpy(&u, &f, sizeof u);
    return u;
}

static inline int dv_f32_is_nan(float f)
{
    uint32_t u = dv_f32_bits(f);
    return (u & 0x7F800000u) == 0x7F800000u && (u & 0x007FFFFFu) != 0u;
}

static inline int dv_f32_is_inf(float f)
{
    return (dv_f32_bits(f) & 0x7FFFFFFFu) == 0x7F800000u;
}

/* Neither NaN nor infinite. */
static inline int dv_f32_is_finite(float f)
{
    return (dv_f32_bits(f) & 0x7F800000u) != 0x7F800000u;
}

/* lo <= f <= hi, false for NaN. */
static inline int dv_f32_in(float f, float lo, float hi)
{
    return !dv_f32_is_nan(f) && f >= lo && f <= hi;
}

static inline int dv_check_heartbeat(const dv_heartbeat_t *m)
{
    if (!dv_is_node(m->sender)) return 1;
    if (!dv_is_rig_state(m->state)) return 2;
    if (m->last_scan_frame < -1 || m->last_scan_frame > 65535) return 3;
    if (m->sender == DV_NODE_PC2 && (m->stepper_position_usteps != 0 || m->last_scan_frame != -1))
        return 4;
    return 0;
}

static inline int dv_check_pose(const dv_pose_t *m)
{
    if (m->status == DV_POSE_STATUS_TRACKED || m->status == DV_POSE_STATUS_REACQUIRED) {
        if (!dv_f32_is_finite(m->x_c_mm) || !dv_f32_is_finite(m->y_c_mm)
            || !dv_f32_is_finite(m->x_b_mm) || !dv_f32_is_finite(m->y_b_mm)
            || !dv_f32_is_finite(m->x_a_mm))
            return 2;
        if (!dv_f32_in(m->heading_deg, -180.0f, 180.0f)) return 3;
        if (dv_f32_is_inf(m->v_b_mm_s)) return 4;
        if (m->height_status == DV_HEIGHT_STATUS_UNKNOWN)
            return dv_f32_is_nan(m->z_c_mm) && dv_f32_is_nan(m->z_b_mm)
                   && dv_f32_is_nan(m->pitch_deg) ? 0 : 6;
        if (!dv_is_height_status(m->height_status)) return 5;
        if (!dv_f32_is_finite(m->z_c_mm) || !dv_f32_is_finite(m->z_b_mm)
            || !dv_f32_in(m->pitch_deg, -90.0f, 90.0f))
            return 7;
        return 0;
    }
    if (m->status == DV_POSE_STATUS_LOST) {
        if (!dv_f32_is_nan(m->x_c_mm) || !dv_f32_is_nan(m->y_c_mm) || !dv_f32_is_nan(m->x_b_mm)
            || !dv_f32_is_nan(m->y_b_mm) || !dv_f32_is_nan(m->heading_deg)
            || !dv_f32_is_nan(m->v_b_mm_s) || !dv_f32_is_nan(m->x_a_mm)
            || m->height_status != DV_HEIGHT_STATUS_UNKNOWN || !dv_f32_is_nan(m->z_c_mm)
            || !dv_f32_is_nan(m->z_b_mm) || !dv_f32_is_nan(m->pitch_deg))
            return 8;
        return 0;
    }
    return 1;
}

static inline int dv_check_profile(const dv_profile_t *m)
{
    const float h[7] = {m->h_a_mm, m->h_b_mm, m->h_c_mm, m->h_r_l_mm, m->h_r_r_mm, m->h_r_mm,
                        m->h_dr_mm};
    uint32_t mask = m->valid_mask, known, sparse, edge, nan = 0;
    int k;
    if (mask & ~(uint32_t)DV_PROFILE_VALID_ALL) return 1;
    known = mask & DV_PROFILE_KNOWN_BITS;
    sparse = (mask >> DV_PROFILE_SPARSE_SHIFT) & DV_PROFILE_KNOWN_BITS;
    edge = mask >> DV_PROFILE_PAST_EDGE_SHIFT;
    if ((known & sparse) || (known & edge) || (sparse & edge)) return 2;
    for (k = 0; k < 7; k++)
        if (dv_f32_is_inf(h[k])) return 3;
    for (k = 0; k < 7; k++)
        if (dv_f32_is_nan(h[k])) nan |= 1u << k;
    if (nan != (DV_PROFILE_KNOWN_BITS & ~known)) return 4;
    return 0;
}

static inline int dv_check_step_req(const dv_step_req_t *m)
{
    (void)m; /* every value is possible: PC1 checks the frame index and the step's range */
    return 0;
}

static inline int dv_check_step_done(const dv_step_done_t *m)
{
    return dv_is_step_status(m->status) ? 0 : 1;
}

static inline int dv_check_scan_ctrl(const dv_scan_ctrl_t *m)
{
    if (!dv_is_scan_command(m->command)) return 1;
    if (!dv_is_scan_mode(m->mode)) return 2;
    if (m->command != DV_SCAN_COMMAND_START || m->mode != DV_SCAN_MODE_HW_TRIGGER)
        return m->mode == 0 && m->start_position_usteps == 0 && m->dark_frames == 0
               && m->frames == 0 && m->coarse_frames == 0 && m->coarse_step_usteps == 0
               && m->fine_step_usteps == 0 && m->frame_period_ms == 0 && m->exposure_us == 0
               ? 0 : 3;
    if (m->frames == 0 || m->coarse_frames > m->frames || m->coarse_step_usteps == 0
        || m->fine_step_usteps == 0 || m->frame_period_ms == 0 || m->exposure_us == 0
        || m->exposure_us >= 1000u * (uint32_t)m->frame_period_ms
        || (uint32_t)m->dark_frames + m->frames > 65536u)
        return 4;
    return 0;
}

static inline int dv_check_nack(const dv_nack_t *m)
{
    if (dv_payload_size(m->refused_msg_id) < 0) return 1;
    if (!dv_is_nack_reason(m->reason)) return 2;
    return 0;
}

/* Field checks of a frame body that passed dv_frame_check: DV_OK or DV_ERR_FIELD; *rule (if
 * not NULL) is set to the number of the rule broken (0: none). */
static inline int dv_field_check(const uint8_t *body, size_t len, int *rule)
{
    const uint8_t *payload = body + DV_HEADER_SIZE;
    int r = -1;
    if (len < DV_HEADER_SIZE) return DV_ERR_LENGTH;
    switch (body[0]) {
@CASES@
    default: return DV_ERR_UNKNOWN_ID;
    }
    if (rule) *rule = r;
    return r == 0 ? DV_OK : DV_ERR_FIELD;
}

/* COBS decoding, length, CRC and field checks of one received frame in[0..in_len) (without its
 * 0x00 delimiters) into body[0..DV_MAX_BODY_SIZE): DV_OK or the first check that failed. */
static inline int dv_frame_decode(const uint8_t *in, size_t in_len, uint8_t *body, size_t *len)
{
    int rc = dv_cobs_decode(in, in_len, body, DV_MAX_BODY_SIZE, len);
    if (rc == DV_OK) rc = dv_frame_check(body, *len);
    if (rc == DV_OK) rc = dv_field_check(body, *len, NULL);
    return rc;
}
"""


def _c_enum_prefix(name: str) -> str:
    """C macro prefix of a Python class name: ``RigState`` -> ``RIG_STATE``."""
    out = ""
    for i, ch in enumerate(name):
        if ch.isupper() and i:
            out += "_"
        out += ch.upper()
    return out


def _first_line(doc: str | None) -> str:
    return (doc or "").splitlines()[0]


def _c_preamble() -> list[str]:
    """The header's comment, include guard, includes and frame-level constants."""
    return [
        "/* dozervision_protocol.h - PC1 <-> PC2 serial protocol (GENERATED, do not edit).",
        " *",
        " * Generated by dozervision.link.protocol_docs.c_header(); regenerate with",
        " *   python -c \"from dozervision.link.protocol_docs import c_header; "
        "print(c_header(), end='')\" \\",
        " *     > include/dozervision_protocol.h",
        " *",
        " * Frame on the wire: 0x00 | COBS(msg_id u8 | seq u16 | payload | crc32) | 0x00.",
        " * Little-endian, packed. crc32 = CRC-32C over the message's schema byte DV_<NAME>_SCHEMA",
        " * (not sent), then msg_id, seq and payload: a peer with another layout fails the CRC.",
        " * seq counts frames per message id (mod 2^16). Payload lengths are fixed per id.",
        " * The structs are the payloads; they match the wire on little-endian CPUs only.",
        " * The rules (heartbeats, steps, scans, versions) are in docs/wire-protocol.md.",
        " */",
        "#ifndef DOZERVISION_PROTOCOL_H",
        "#define DOZERVISION_PROTOCOL_H",
        "",
        "#include <stddef.h>",
        "#include <stdint.h>",
        "#include <string.h>",
        "",
        "#if defined(__BYTE_ORDER__) && __BYTE_ORDER__ != __ORDER_LITTLE_ENDIAN__",
        "#error \"dozervision_protocol.h: the packed structs assume a little-endian CPU\"",
        "#endif",
        "",
        f"#define DV_PROTOCOL_VERSION {p.PROTOCOL_VERSION}",
        f"#define DV_BAUD {p.BAUD}",
        "#define DV_FRAME_DELIMITER 0x00",
        f"#define DV_HEADER_SIZE {p.HEADER_SIZE} /* msg_id u8 + seq u16 */",
        f"#define DV_CRC_SIZE {p.CRC_SIZE} /* CRC-32C, little-endian */",
        f"#define DV_CRC32C_CHECK 0x{p.CRC32C_CHECK:08X}u /* CRC-32C of \"123456789\" */",
        f"#define DV_MAX_BODY_SIZE {p.MAX_BODY_SIZE} /* longest msg_id..crc32 */",
        f"#define DV_MAX_ENCODED_SIZE {p.MAX_ENCODED_SIZE} /* longest COBS body, no delimiters */",
        f"#define DV_MAX_WIRE_SIZE {p.MAX_ENCODED_SIZE + 2} /* longest frame with delimiters */",
        f"#define DV_HEARTBEAT_PERIOD_MS {round(1000 / p.HEARTBEAT_HZ)} "
        "/* each side's heartbeat period, at most */",
        f"#define DV_LINK_LOST_MS {round(1000 * p.LINK_LOST_S)} "
        "/* silence after which a peer counts as lost (PC2: [serial] pc1_lost_after) */",
        "",
        "#define DV_OK 0",
        "#define DV_ERR_COBS (-1)",
        "#define DV_ERR_LENGTH (-2)",
        "#define DV_ERR_UNKNOWN_ID (-3)",
        "#define DV_ERR_CRC (-4)",
        "#define DV_ERR_FIELD (-5) /* passed the CRC, but breaks a field check */",
        "",
    ]


def _c_message_defines(rows: list[p.MessageInfo]) -> list[str]:
    """Id, payload size, wire size and schema byte macros of every message."""
    h = ["/* Message ids, payload sizes (bytes), wire sizes (bytes, worst case with delimiters),",
         " * schema bytes. */"]
    for r in rows:
        n = r.name
        h += [
            f"#define DV_MSG_{n} 0x{r.msg_id:02X}u /* {r.direction} */",
            f"#define DV_{n}_PAYLOAD_SIZE {r.payload_size}",
            f"#define DV_{n}_WIRE_SIZE {r.frame_size}",
            f"#define DV_{n}_SCHEMA 0x{r.schema:02X}u",
        ]
    h.append("")
    return h


def _c_enum_defines() -> list[str]:
    """One DV_<ENUM>_<MEMBER> macro per member of each enumeration, a blank line after each;
    the ProfileValid masks and shifts."""
    h = []
    for e in ENUM_DOCS:
        prefix = _c_enum_prefix(e.__name__)
        h.append(f"/* {e.__name__}: {_first_line(e.__doc__)} */")
        for m in e:
            value = f"0x{int(m.value):06X}u" if issubclass(e, IntFlag) else str(int(m.value))
            h.append(f"#define DV_{prefix}_{m.name} {value}")
        h.append("")
    every = 0
    for m in p.ProfileValid:
        every |= int(m)
    h += [f"#define DV_PROFILE_VALID_ALL 0x{every:06X}u /* every ProfileValid bit */",
          "#define DV_PROFILE_KNOWN_BITS 0x7Fu /* the known bits; one per variable */",
          f"#define DV_PROFILE_SPARSE_SHIFT {p.PROFILE_SPARSE_SHIFT}",
          f"#define DV_PROFILE_PAST_EDGE_SHIFT {p.PROFILE_PAST_EDGE_SHIFT}", ""]
    return h


def _c_structs(rows: list[p.MessageInfo]) -> list[str]:
    """The packed payload struct of every message, each field commented with offset and unit."""
    h = ["#pragma pack(push, 1)"]
    for r in rows:
        h += ["", f"/* {r.name} (0x{r.msg_id:02X}, {r.direction}): {_first_line(r.cls.__doc__)} */",
              "typedef struct {"]
        for f in r.fields:
            unit = f" [{f.unit}]" if f.unit else ""
            values = f" (DV_{_c_enum_prefix(f.enum)}_*)" if f.enum else ""
            h.append(f"    {f.c_type} {f.name}; /* @{f.offset}{unit} {f.doc}{values} */")
        h.append(f"}} dv_{r.name.lower()}_t;")
    h += ["", "#pragma pack(pop)", ""]
    return h


def _c_static_asserts(rows: list[p.MessageInfo]) -> list[str]:
    """Compile-time checks of every struct's size and field offsets, and of float's size."""
    h = []
    for r in rows:
        t = f"dv_{r.name.lower()}_t"
        h.append(f"_Static_assert(sizeof({t}) == DV_{r.name}_PAYLOAD_SIZE, \"{t} size\");")
        for f in r.fields:
            h.append(f"_Static_assert(offsetof({t}, {f.name}) == {f.offset}, \"{t}.{f.name}\");")
    h += ["_Static_assert(sizeof(float) == 4, \"float must be IEEE-754 binary32\");", ""]
    return h


def _c_switch(rows: list[p.MessageInfo], comment: str, function: str, suffix: str) -> list[str]:
    """``static inline int function(uint8_t msg_id)``: DV_<NAME>_<suffix> by id, -1 if unknown."""
    h = [f"/* {comment} */",
         f"static inline int {function}(uint8_t msg_id)", "{", "    switch (msg_id) {"]
    for r in rows:
        h.append(f"    case DV_MSG_{r.name}: return DV_{r.name}_{suffix};")
    h += ["    default: return -1;", "    }", "}"]
    return h


def _c_enum_membership() -> list[str]:
    """``dv_is_<enum>(v)``: 1 if ``v`` is a member of the enumeration (not for flags)."""
    h = ["", "/* Enumeration membership: 1 if v is a member. */"]
    for e in ENUM_DOCS:
        if issubclass(e, IntFlag):
            continue
        prefix = _c_enum_prefix(e.__name__)
        cases = " ".join(f"case DV_{prefix}_{m.name}:" for m in e)
        h += [f"static inline int dv_is_{prefix.lower()}(uint32_t v)", "{",
              "    switch (v) {", f"    {cases} return 1;", "    default: return 0;", "    }",
              "}"]
    return h


def _c_crc_table() -> list[str]:
    """The 256-entry CRC-32C table, eight words a line."""
    t = p.CRC32C_TABLE
    h = ["", "/* CRC-32C table: entry i is the CRC register after shifting the byte i through. */",
         "static const uint32_t dv_crc32c_table[256] = {"]
    for i in range(0, 256, 6):
        h.append("    " + " ".join(f"0x{v:08X}u," for v in t[i:i + 6]))
    h.append("};")
    return h


def _c_field_check_cases(rows: list[p.MessageInfo]) -> str:
    lines = []
    for r in rows:
        n = r.name.lower()
        lines += [f"    case DV_MSG_{r.name}: {{",
                  f"        dv_{n}_t m;",
                  "        if (len < DV_HEADER_SIZE + sizeof m) return DV_ERR_LENGTH;",
                  "        memcpy(&m, payload, sizeof m);",
                  f"        r = dv_check_{n}(&m);",
                  "        break;",
                  "    }"]
    return "\n".join(lines)


def c_header() -> str:
    """Text of ``include/dozervision_protocol.h``: packed structs, ids, schema bytes, helpers,
    field checks."""
    rows = p.message_table()
    h = [
        *_c_preamble(),
        *_c_message_defines(rows),
        *_c_enum_defines(),
        *_c_structs(rows),
        *_c_static_asserts(rows),
        *_c_switch(rows, "Payload size of a message id (bytes), -1 if unknown.", "dv_payload_size",
                   "PAYLOAD_SIZE"),
        "",
        *_c_switch(rows, "Schema byte of a message id, -1 if unknown.", "dv_schema_byte", "SCHEMA"),
        *_c_enum_membership(),
        *_c_crc_table(),
        _C_CRC_AND_COBS.rstrip("\n"),
        _C_FIELD_CHECKS.replace("@CASES@", _c_field_check_cases(rows)).rstrip("\n"),
        "",
        "#endif /* DOZERVISION_PROTOCOL_H */",
        "",
    ]
    return "\n".join(h)
