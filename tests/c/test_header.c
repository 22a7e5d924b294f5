/* Checks include/dozervision_protocol.h against the Python side (tests/test_protocol.py).
 *
 * Usage (hex strings without separators, one item per stdin line):
 *   test_header info              sizes, ids, schema bytes, CRC check value
 *   test_header crc    < hex      CRC-32C of each line
 *   test_header cobs   < hex      COBS encoding of each line (and checks it decodes back)
 *   test_header decode < hex      decode each wire frame (no field checks) as PC1 would, in
 *                                 buffers of PC1's sizes: a chunk longer than
 *                                 DV_MAX_ENCODED_SIZE is a length error, the rest is copied
 *                                 into a buffer of exactly its size and decoded into one of
 *                                 DV_MAX_BODY_SIZE bytes (so that -fsanitize=address sees any
 *                                 access past either): "ERR <code>" or "<id> <seq> <fields>"
 *                                 (floats printed as their 32-bit pattern in hex)
 *   test_header check  < hex      field checks of each payload line "<id> <payload hex>":
 *                                 the rule number dv_check_<name> returns (0: valid)
 *   test_header stream FILE       a receiver fed FILE byte by byte, with the field checks: one
 *                                 line per frame ("OK <id> <seq> <fields>" or
 *                                 "ERR <code> <rule>"), then "TOTAL ok cobs length unknown crc
 *                                 field"
 *   test_header encode_step_done SEQ SCAN_ID FRAME_INDEX STATUS POSITION   wire frame in hex
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "dozervision_protocol.h"

#define LINE_MAX_CHARS 20000

static size_t parse_hex(const char *s, uint8_t *out, size_t cap)
{
    size_t n = 0;
    while (s[0] && s[1] && s[0] != '\n' && n < cap) {
        unsigned v;
        if (sscanf(s, "%2x", &v) != 1) break;
        out[n++] = (uint8_t)v;
        s += 2;
    }
    return n;
}

static void print_hex(const uint8_t *b, size_t n)
{
    size_t i;
    for (i = 0; i < n; i++) printf("%02x", b[i]);
    printf("\n");
}

static unsigned long f32_bits(float f)
{
    uint32_t u;
    memcpy(&u, &f, 4);
    return (unsigned long)u;
}

#define U(x) printf(" %llu", (unsigned long long)(x))
#define I(x) printf(" %lld", (long long)(x))
#define F(x) printf(" %08lx", f32_bits(x))

static void print_fields(uint8_t id, const uint8_t *payload)
{
    switch (id) {
    case DV_MSG_HEARTBEAT: {
        dv_heartbeat_t m;
        memcpy(&m, payload, sizeof m);
        U(m.protocol_version); U(m.sender); U(m.state); U(m.uptime_ms); U(m.rx_crc_errors);
        U(m.rx_seq_gaps); U(m.rx_frames_ok); I(m.stepper_position_usteps); I(m.last_scan_frame);
        break;
    }
    case DV_MSG_POSE: {
        dv_pose_t m;
        memcpy(&m, payload, sizeof m);
        U(m.capture_time_us); U(m.age_us); U(m.frame); F(m.x_c_mm); F(m.y_c_mm); F(m.x_b_mm);
        F(m.y_b_mm); F(m.heading_deg); F(m.v_b_mm_s); F(m.x_a_mm); U(m.status); F(m.z_c_mm);
        F(m.z_b_mm); F(m.pitch_deg); U(m.height_status);
        break;
    }
    case DV_MSG_PROFILE: {
        dv_profile_t m;
        memcpy(&m, payload, sizeof m);
        U(m.frame); U(m.capture_time_us); F(m.h_a_mm); F(m.h_b_mm); F(m.h_c_mm); F(m.h_r_l_mm);
        F(m.h_r_r_mm); F(m.h_r_mm); F(m.h_dr_mm); U(m.valid_mask);
        break;
    }
    case DV_MSG_STEP_REQ: {
        dv_step_req_t m;
        memcpy(&m, payload, sizeof m);
        U(m.scan_id); U(m.frame_index); I(m.target_position_usteps);
        break;
    }
    case DV_MSG_STEP_DONE: {
        dv_step_done_t m;
        memcpy(&m, payload, sizeof m);
        U(m.scan_id); U(m.frame_index); U(m.status); I(m.actual_position_usteps);
        break;
    }
    case DV_MSG_SCAN_CTRL: {
        dv_scan_ctrl_t m;
        memcpy(&m, payload, sizeof m);
        U(m.scan_id); U(m.command); U(m.mode); I(m.start_position_usteps); U(m.dark_frames);
        U(m.frames); U(m.coarse_frames); U(m.coarse_step_usteps); U(m.fine_step_usteps);
        U(m.frame_period_ms); U(m.exposure_us);
        break;
    }
    case DV_MSG_NACK: {
        dv_nack_t m;
        memcpy(&m, payload, sizeof m);
        U(m.refused_msg_id); U(m.refused_seq); U(m.reason);
        break;
    }
    default:
        printf(" ?");
    }
}

static int info(void)
{
    static const uint8_t check[] = "123456789";
    printf("version %d\n", DV_PROTOCOL_VERSION);
    printf("crc_check %08lx %d\n", (unsigned long)dv_crc32c(check, 9),
           dv_crc32c(check, 9) == DV_CRC32C_CHECK);
    printf("max %d %d %d\n", DV_MAX_BODY_SIZE, DV_MAX_ENCODED_SIZE, DV_MAX_WIRE_SIZE);
    printf("link %d %d\n", DV_HEARTBEAT_PERIOD_MS, DV_LINK_LOST_MS);
#define MSG(NAME, T)                                                                         \
    printf("%s %u %zu %d %d %d\n", #NAME, (unsigned)DV_MSG_##NAME, sizeof(T),                \
           dv_payload_size(DV_MSG_##NAME), dv_schema_byte(DV_MSG_##NAME), DV_##NAME##_WIRE_SIZE)
    MSG(HEARTBEAT, dv_heartbeat_t);
    MSG(POSE, dv_pose_t);
    MSG(PROFILE, dv_profile_t);
    MSG(STEP_REQ, dv_step_req_t);
    MSG(STEP_DONE, dv_step_done_t);
    MSG(SCAN_CTRL, dv_scan_ctrl_t);
    MSG(NACK, dv_nack_t);
#undef MSG
    return 0;
}

/* The field-check rule number of one payload: the same dispatch as dv_field_check. */
static int check_payload(uint8_t id, const uint8_t *payload, size_t n)
{
    uint8_t body[DV_MAX_BODY_SIZE] = {0};
    int rule = -1, rc;
    if (n + DV_HEADER_SIZE > sizeof body) return -100;
    body[0] = id;
    memcpy(body + DV_HEADER_SIZE, payload, n);
    rc = dv_field_check(body, DV_HEADER_SIZE + n, &rule);
    if (rc != DV_OK && rc != DV_ERR_FIELD) return rc * 100;
    return rule;
}

/* One frame without delimiters, in PC1-sized buffers allocated to their exact sizes. */
static void decode_like_pc1(const uint8_t *chunk, size_t n)
{
    uint8_t *enc, *body;
    size_t k = 0;
    int rc;
    if (memchr(chunk, 0, n) != NULL) { /* two chunks on one line: not one frame */
        printf("ERR %d\n", DV_ERR_COBS);
        return;
    }
    if (n > DV_MAX_ENCODED_SIZE) { /* a receiver drops it before decoding */
        printf("ERR %d\n", DV_ERR_LENGTH);
        return;
    }
    enc = malloc(n ? n : 1);
    body = malloc(DV_MAX_BODY_SIZE);
    if (enc == NULL || body == NULL) exit(9);
    memcpy(enc, chunk, n);
    rc = dv_cobs_decode(enc, n, body, DV_MAX_BODY_SIZE, &k);
    if (rc == DV_OK) rc = dv_frame_check(body, k);
    if (rc != DV_OK) {
        printf("ERR %d\n", rc);
    } else {
        printf("%u %u", (unsigned)body[0], (unsigned)dv_frame_seq(body));
        print_fields(body[0], body + DV_HEADER_SIZE);
        printf("\n");
    }
    free(enc);
    free(body);
}

static int each_line(int mode)
{
    static char line[LINE_MAX_CHARS];
    static uint8_t in[LINE_MAX_CHARS / 2], enc[LINE_MAX_CHARS], dec[LINE_MAX_CHARS];
    while (fgets(line, sizeof line, stdin)) {
        if (mode == 'k') {
            unsigned id;
            char *sp = strchr(line, ' ');
            size_t n;
            if (sp == NULL || sscanf(line, "%u", &id) != 1) return 6;
            n = parse_hex(sp + 1, in, sizeof in);
            printf("%d\n", check_payload((uint8_t)id, in, n));
            continue;
        }
        size_t n = parse_hex(line, in, sizeof in);
        if (mode == 'c') {
            printf("%08lx\n", (unsigned long)dv_crc32c(in, n));
        } else if (mode == 'o') {
            size_t m = dv_cobs_encode(in, n, enc, sizeof enc), k = 0;
            if (m == 0 || memchr(enc, 0, m) != NULL) return 2;
            if (dv_cobs_decode(enc, m, dec, sizeof dec, &k) != DV_OK || k != n) return 3;
            if (n && memcmp(dec, in, n) != 0) return 4;
            print_hex(enc, m);
        } else {
            /* one wire frame: strip the delimiters */
            size_t a = 0, b = n;
            while (a < b && in[a] == 0) a++;
            while (b > a && in[b - 1] == 0) b--;
            decode_like_pc1(in + a, b - a);
        }
    }
    return 0;
}

/* A receiver as PC1 would write it: bytes up to the next 0x00, skipping an empty chunk,
 * dropping a chunk longer than any frame, then COBS, length, CRC and field checks. */
static long totals[6]; /* ok, cobs, length, unknown id, crc, field */

static void frame_result(const uint8_t *enc, size_t n)
{
    uint8_t body[DV_MAX_BODY_SIZE];
    size_t len = 0;
    int rule = 0;
    int rc = dv_cobs_decode(enc, n, body, sizeof body, &len);
    if (rc == DV_OK) rc = dv_frame_check(body, len);
    if (rc == DV_OK) rc = dv_field_check(body, len, &rule);
    if (rc != DV_OK) {
        totals[-rc]++;
        printf("ERR %d %d\n", rc, rule);
        return;
    }
    totals[0]++;
    printf("OK %u %u", (unsigned)body[0], (unsigned)dv_frame_seq(body));
    print_fields(body[0], body + DV_HEADER_SIZE);
    printf("\n");
}

static int stream(const char *path)
{
    static uint8_t enc[DV_MAX_ENCODED_SIZE];
    size_t n_enc = 0;
    int discarding = 1, c;
    FILE *f = fopen(path, "rb");
    if (f == NULL) return 7;
    while ((c = fgetc(f)) != EOF) {
        if (c != DV_FRAME_DELIMITER) {
            if (discarding) continue;
            if (n_enc < sizeof enc) {
                enc[n_enc++] = (uint8_t)c;
            } else { /* longer than any frame: a length error, dropped up to the next 0x00 */
                totals[-DV_ERR_LENGTH]++;
                printf("ERR %d 0\n", DV_ERR_LENGTH);
                discarding = 1;
                n_enc = 0;
            }
            continue;
        }
        if (!discarding && n_enc > 0) frame_result(enc, n_enc);
        n_enc = 0;
        discarding = 0;
    }
    fclose(f);
    printf("TOTAL %ld %ld %ld %ld %ld %ld\n", totals[0], totals[1], totals[2], totals[3],
           totals[4], totals[5]);
    return 0;
}

static int encode_step_done(char **argv)
{
    dv_step_done_t m;
    uint8_t out[DV_MAX_WIRE_SIZE];
    size_t n;
    uint16_t seq = (uint16_t)strtoul(argv[0], NULL, 10);
    m.scan_id = (uint16_t)strtoul(argv[1], NULL, 10);
    m.frame_index = (uint16_t)strtoul(argv[2], NULL, 10);
    m.status = (uint8_t)strtoul(argv[3], NULL, 10);
    m.actual_position_usteps = (int32_t)strtol(argv[4], NULL, 10);
    n = dv_encode_frame(DV_MSG_STEP_DONE, seq, &m, sizeof m, out, sizeof out);
    if (n != DV_STEP_DONE_WIRE_SIZE) return 5;
    print_hex(out, n);
    return 0;
}

int main(int argc, char **argv)
{
    if (argc >= 2 && strcmp(argv[1], "info") == 0) return info();
    if (argc >= 2 && strcmp(argv[1], "crc") == 0) return each_line('c');
    if (argc >= 2 && strcmp(argv[1], "cobs") == 0) return each_line('o');
    if (argc >= 2 && strcmp(argv[1], "decode") == 0) return each_line('d');
    if (argc >= 2 && strcmp(argv[1], "check") == 0) return each_line('k');
    if (argc == 3 && strcmp(argv[1], "stream") == 0) return stream(argv[2]);
    if (argc == 7 && strcmp(argv[1], "encode_step_done") == 0) return encode_step_done(argv + 2);
    fprintf(stderr, "usage: see the comment at the top of test_header.c\n");
    return 1;
}
