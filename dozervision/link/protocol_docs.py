"""Texts generated from the protocol definitions of :mod:`dozervision.link.protocol`.

* :func:`c_header`: ``include/dozervision_protocol.h`` for PC1's C code (packed payload structs,
  message ids, sizes and schema bytes, the enums, CRC-16/MCRF4XX, COBS and frame helpers). A
  test checks that the committed header is this function's output, byte for byte.
* :func:`message_table_markdown`: the tables of docs/wire-protocol.md (a test keeps the page's
  copy identical).

Nothing here is needed to encode or decode a frame; the wire format itself is in
:mod:`~dozervision.link.protocol`.
"""

from __future__ import annotations

from enum import IntEnum, IntFlag

from dozervision.link import protocol as p

__all__ = ["c_header", "message_table_markdown"]

# --------------------------------------------------------------------------------------------
# Markdown message table (docs/wire-protocol.md)
# --------------------------------------------------------------------------------------------


def message_table_markdown(baud: int = p.BAUD) -> str:
    """The message table as Markdown (a summary table, then one field table per message)."""
    rows = p.message_table(baud)
    lines = [
        f"Frame: `0x00 | COBS(msg_id u8 | seq u16 | payload | crc16) | 0x00`, little-endian, "
        f"CRC-16/MCRF4XX + schema byte; protocol version {p.PROTOCOL_VERSION}; rates at "
        f"{baud} baud 8N1.",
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
                  "", "| offset | field | type | unit | meaning |", "|---:|---|---|---|---|"]
        for f in r.fields:
            meaning = f.doc + (f" ({f.enum})" if f.enum else "")
            lines.append(
                f"| {f.offset} | `{f.name}` | {f.wire_type} | {f.unit or '-'} | {meaning} |"
            )
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------
# C header for PC1
# --------------------------------------------------------------------------------------------

#: The enumerations written to the header as DV_<ENUM>_<MEMBER> macros, in this order.
_C_ENUMS: tuple[type[IntEnum] | type[IntFlag], ...] = (
    p.Node, p.RigState, p.PoseStatus, p.StepStatus, p.ScanCommand, p.NackReason, p.ProfileValid,
)

_C_FUNCTIONS = r"""
/* ---- CRC-16/MCRF4XX (X.25 as in MAVLink): poly 0x1021 reflected, init 0xFFFF, no xorout ---- */

static inline uint16_t dv_crc16_mcrf4xx_update(uint16_t crc, const uint8_t *data, size_t len)
{
    while (len--) {
        uint8_t t = (uint8_t)(*data++ ^ (uint8_t)(crc & 0xFFu));
        t = (uint8_t)(t ^ (uint8_t)(t << 4));
        crc = (uint16_t)((crc >> 8) ^ ((uint16_t)t << 8) ^ ((uint16_t)t << 3) ^ (t >> 4));
    }
    return crc;
}

/* CRC-16/MCRF4XX of data[0..len); dv_crc16_mcrf4xx("123456789", 9) == 0x6F91. */
static inline uint16_t dv_crc16_mcrf4xx(const uint8_t *data, size_t len)
{
    return dv_crc16_mcrf4xx_update(DV_CRC_INIT, data, len);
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

/* Check a COBS-decoded frame body (msg_id | seq | payload | crc16): DV_OK, DV_ERR_LENGTH,
 * DV_ERR_UNKNOWN_ID or DV_ERR_CRC. On DV_OK the payload is body + DV_HEADER_SIZE. */
static inline int dv_frame_check(const uint8_t *body, size_t len)
{
    int psize;
    uint8_t schema;
    uint16_t crc;
    if (len == 0) return DV_ERR_LENGTH;
    psize = dv_payload_size(body[0]);
    if (psize < 0) return DV_ERR_UNKNOWN_ID;
    if (len != (size_t)psize + DV_HEADER_SIZE + DV_CRC_SIZE) return DV_ERR_LENGTH;
    schema = (uint8_t)dv_schema_byte(body[0]);
    crc = dv_crc16_mcrf4xx_update(DV_CRC_INIT, body, len - DV_CRC_SIZE);
    crc = dv_crc16_mcrf4xx_update(crc, &schema, 1);
    if (crc != (uint16_t)(body[len - 2] | (body[len - 1] << 8))) return DV_ERR_CRC;
    return DV_OK;
}

/* Sequence number of a checked frame body. */
static inline uint16_t dv_frame_seq(const uint8_t *body)
{
    return (uint16_t)(body[1] | (body[2] << 8));
}

/* Build the wire frame 0x00 | COBS(msg_id | seq | payload | crc16) | 0x00 into out.
 * payload_len must be the message's payload size. Returns the number of bytes written, or 0
 * (unknown id, wrong payload_len, out too small: DV_MAX_WIRE_SIZE always suffices). */
static inline size_t dv_encode_frame(uint8_t msg_id, uint16_t seq, const void *payload,
                                     size_t payload_len, uint8_t *out, size_t out_cap)
{
    uint8_t body[DV_MAX_BODY_SIZE];
    int psize = dv_payload_size(msg_id);
    uint8_t schema;
    uint16_t crc;
    size_t n;
    if (psize < 0 || (size_t)psize != payload_len || out_cap < 2) return 0;
    body[0] = msg_id;
    body[1] = (uint8_t)(seq & 0xFFu);
    body[2] = (uint8_t)(seq >> 8);
    memcpy(body + DV_HEADER_SIZE, payload, payload_len);
    schema = (uint8_t)dv_schema_byte(msg_id);
    crc = dv_crc16_mcrf4xx_update(DV_CRC_INIT, body, DV_HEADER_SIZE + payload_len);
    crc = dv_crc16_mcrf4xx_update(crc, &schema, 1);
    body[DV_HEADER_SIZE + payload_len] = (uint8_t)(crc & 0xFFu);
    body[DV_HEADER_SIZE + payload_len + 1] = (uint8_t)(crc >> 8);
    out[0] = 0;
    n = dv_cobs_encode(body, payload_len + DV_HEADER_SIZE + DV_CRC_SIZE, out + 1, out_cap - 2);
    if (n == 0) return 0;
    out[n + 1] = 0;
    return n + 2;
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
        " * Frame on the wire: 0x00 | COBS(msg_id u8 | seq u16 | payload | crc16) | 0x00.",
        " * Little-endian, packed. crc16 = CRC-16/MCRF4XX over msg_id, seq and payload, then over",
        " * the message's schema byte DV_<NAME>_SCHEMA (a peer with another layout fails the CRC).",
        " * seq counts frames per message id (mod 2^16). Payload lengths are fixed per id.",
        " * The structs are the payloads; they match the wire on little-endian CPUs only.",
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
        f"#define DV_CRC_SIZE {p.CRC_SIZE}",
        "#define DV_CRC_INIT 0xFFFFu",
        f"#define DV_MAX_BODY_SIZE {p.MAX_BODY_SIZE} /* longest msg_id..crc16 */",
        f"#define DV_MAX_ENCODED_SIZE {p.MAX_ENCODED_SIZE} /* longest COBS body, no delimiters */",
        f"#define DV_MAX_WIRE_SIZE {p.MAX_ENCODED_SIZE + 2} /* longest frame with delimiters */",
        "",
        "#define DV_OK 0",
        "#define DV_ERR_COBS (-1)",
        "#define DV_ERR_LENGTH (-2)",
        "#define DV_ERR_UNKNOWN_ID (-3)",
        "#define DV_ERR_CRC (-4)",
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
    """One DV_<ENUM>_<MEMBER> macro per member of each enumeration, a blank line after each."""
    h = []
    for e in _C_ENUMS:
        prefix = _c_enum_prefix(e.__name__)
        h.append(f"/* {e.__name__}: {_first_line(e.__doc__)} */")
        for m in e:
            h.append(f"#define DV_{prefix}_{m.name} {int(m.value)}")
        h.append("")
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


def c_header() -> str:
    """Text of ``include/dozervision_protocol.h``: packed structs, ids, schema bytes, helpers."""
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
        _C_FUNCTIONS.rstrip("\n"),
        "",
        "#endif /* DOZERVISION_PROTOCOL_H */",
        "",
    ]
    return "\n".join(h)
