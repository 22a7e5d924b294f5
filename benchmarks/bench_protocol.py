"""Benchmark: the protocol decoder against corrupted frames, by class of corruption.

Each trial feeds the decoder one corrupted frame followed by one clean frame. The decoder must
return the clean frame (resynchronisation) and, if it accepts the corrupted one at all, exactly
the frame before corruption (e.g. an extra 0x00 next to a delimiter is harmless). Anything else
accepted is a *false accept*. Every false accept of the plain decoder is also checked against
the field validation (:func:`dozervision.link.protocol.field_error`, what ``Decoder(validate=True)``
adds, used by the link and sim-pc1) and against the direction the receiving side expects.

Classes (``body`` = the CRC-protected msg_id..crc16 before COBS; ``wire`` = the COBS bytes
between the delimiters, code bytes included):

=============  =================================================================  ==========
class          corruption                                                         CRC-16
=============  =================================================================  ==========
body-bit1..3   1, 2 or 3 flipped bits in the body                                 always
body-burst16   one burst of 2..16 bits (first and last flipped) in the body       always
wire-bit1..3   1, 2 or 3 flipped bits on the wire (a COBS code byte moves zeros)  usually
wire-burst16   one burst of 2..16 bits on the wire                                usually
drop / insert  one byte deleted / one random byte inserted (delimiters included)  usually
garbage        a frame-shaped random body: known id, right length, random rest    2**-16
noise          random non-zero bytes of random length 1..60                       usually
mixed          1 (80 %) or 2-4 substitutions / bit flips / insertions / deletions  usually
=============  =================================================================  ==========

    python benchmarks/bench_protocol.py              # 10**6 mixed + 10**6 garbage + 10**5 x 10
    python benchmarks/bench_protocol.py --scale 0.1  # a tenth of that

tests/test_protocol.py runs :func:`run` (the mixed class) with 10**5 trials;
benchmarks/bench_link.py reports the decoder's throughput (:func:`throughput`).
"""

from __future__ import annotations

import argparse
import math
import random
import struct
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

try:
    from dozervision.link import protocol as p
except ImportError:  # run from a checkout without installing
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from dozervision.link import protocol as p


def random_message(rng: random.Random) -> p.Message:
    """A random, valid message of a random type, with plausible values (a few NaN/lost)."""

    def f(lo: float, hi: float) -> float:
        return rng.uniform(lo, hi)

    k = rng.randrange(7)
    if k == 0:
        sender = rng.choice(list(p.Node))
        pc1 = sender == p.Node.PC1
        return p.Heartbeat(
            p.PROTOCOL_VERSION, sender, rng.choice(list(p.RigState)),
            rng.getrandbits(32), rng.getrandbits(rng.randrange(1, 33)),
            rng.getrandbits(rng.randrange(1, 33)), rng.getrandbits(32),
            rng.randrange(-(1 << 20), 1 << 20) if pc1 else 0,
            rng.randrange(-1, 400) if pc1 else -1,
        )
    if k == 1:
        if rng.random() < 0.1:
            return p.Pose.lost(rng.getrandbits(48), rng.getrandbits(16), rng.getrandbits(20))
        return p.Pose(
            rng.getrandbits(48), rng.getrandbits(16), rng.getrandbits(20), f(0, 1200),
            f(0, 500), f(0, 1200), f(0, 500), f(-180, 180), f(-300, 300), f(0, 1400),
            rng.choice([p.PoseStatus.TRACKED, p.PoseStatus.REACQUIRED]),
        )
    if k == 2:
        heights = {
            name: (f(-5, 40) if rng.random() < 0.9 else None)
            for name in ("h_a_mm", "h_b_mm", "h_c_mm", "h_r_l_mm", "h_r_r_mm", "h_r_mm", "h_dr_mm")
        }
        return p.Profile.from_heights(rng.getrandbits(20), rng.getrandbits(48), **heights)
    if k == 3:
        return p.StepReq(rng.getrandbits(16), rng.randrange(276), rng.randrange(-4000, 4000))
    if k == 4:
        return p.StepDone(
            rng.getrandbits(16), rng.randrange(276), rng.choice(list(p.StepStatus)),
            rng.randrange(-4000, 4000),
        )
    if k == 5:
        return p.ScanCtrl(rng.getrandbits(16), rng.choice(list(p.ScanCommand)))
    return p.Nack(rng.choice(sorted(p.MESSAGES)), rng.getrandbits(16),
                  rng.choice(list(p.NackReason)))


# ---- corruptions ---------------------------------------------------------------------------


def corrupt(frame: bytes, rng: random.Random) -> bytes:
    """``frame`` with 1 (80 %) or 2-4 random substitutions/bit flips/insertions/deletions."""
    b = bytearray(frame)
    for _ in range(1 if rng.random() < 0.8 else rng.randint(2, 4)):
        op = rng.randrange(4)
        if op == 0 and b:
            i = rng.randrange(len(b))
            b[i] = (b[i] + rng.randrange(1, 256)) & 0xFF
        elif op == 1 and b:
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        elif op == 2:
            b.insert(rng.randrange(len(b) + 1), rng.randrange(256))
        elif b:
            del b[rng.randrange(len(b))]
    return bytes(b)


def _flip_bits(data: bytes, positions: list[int]) -> bytes:
    x = int.from_bytes(data, "little")
    for pos in positions:
        x ^= 1 << pos
    return x.to_bytes(len(data), "little")


def _bits(rng: random.Random, n_bits: int, k: int) -> list[int]:
    return rng.sample(range(n_bits), k)


def _burst(rng: random.Random, n_bits: int) -> list[int]:
    length = rng.randint(2, 16)
    start = rng.randrange(n_bits - length + 1)
    inner = [start + i for i in range(1, length - 1) if rng.random() < 0.5]
    return [start, start + length - 1, *inner]


def _on_body(pick: Callable[[random.Random, int], list[int]]) -> Callable:
    def c(frame: bytes, rng: random.Random) -> bytes:
        body = p.cobs_decode(frame[1:-1])
        return b"\x00" + p.cobs_encode(_flip_bits(body, pick(rng, 8 * len(body)))) + b"\x00"
    return c


def _on_wire(pick: Callable[[random.Random, int], list[int]]) -> Callable:
    def c(frame: bytes, rng: random.Random) -> bytes:
        inner = frame[1:-1]
        return b"\x00" + _flip_bits(inner, pick(rng, 8 * len(inner))) + b"\x00"
    return c


def _drop(frame: bytes, rng: random.Random) -> bytes:
    i = rng.randrange(len(frame))
    return frame[:i] + frame[i + 1:]


def _insert(frame: bytes, rng: random.Random) -> bytes:
    i = rng.randrange(len(frame) + 1)
    return frame[:i] + bytes([rng.randrange(256)]) + frame[i:]


_CLASSES = [p.MESSAGES[k] for k in sorted(p.MESSAGES)]


def _garbage(frame: bytes, rng: random.Random) -> bytes:
    cls = rng.choice(_CLASSES)
    body = struct.pack("<B", cls.MSG_ID) + rng.randbytes(p.HEADER_SIZE - 1 + cls.PAYLOAD_SIZE
                                                         + p.CRC_SIZE)
    return b"\x00" + p.cobs_encode(body) + b"\x00"


def _noise(frame: bytes, rng: random.Random) -> bytes:
    return bytes(rng.randrange(1, 256) for _ in range(rng.randint(1, 60)))


#: name -> (corruptor, guaranteed detected by CRC-16 alone)
CORRUPTIONS: dict[str, tuple[Callable[[bytes, random.Random], bytes], bool]] = {
    "body-bit1": (_on_body(lambda r, n: _bits(r, n, 1)), True),
    "body-bit2": (_on_body(lambda r, n: _bits(r, n, 2)), True),
    "body-bit3": (_on_body(lambda r, n: _bits(r, n, 3)), True),
    "body-burst16": (_on_body(_burst), True),
    "wire-bit1": (_on_wire(lambda r, n: _bits(r, n, 1)), False),
    "wire-bit2": (_on_wire(lambda r, n: _bits(r, n, 2)), False),
    "wire-bit3": (_on_wire(lambda r, n: _bits(r, n, 3)), False),
    "wire-burst16": (_on_wire(_burst), False),
    "drop": (_drop, False),
    "insert": (_insert, False),
    "garbage": (_garbage, False),
    "noise": (_noise, False),
    "mixed": (corrupt, False),
}


def same(a: p.Message, b: p.Message) -> bool:
    """Same message type and the same bytes on the wire (NaN == NaN)."""
    return type(a) is type(b) and (a == b or a.pack() == b.pack())


@dataclass
class FuzzResult:
    trials: int
    corrupted_rejected: int  # corrupted frame not accepted (the normal outcome)
    corrupted_harmless: int  # corrupted frame accepted and identical to what was sent
    false_accepts: int  # accepted frame that was never sent (plain decoder)
    clean_lost: int  # clean frame after a corrupted one not recovered
    stats: p.DecoderStats
    seconds: float
    bytes_fed: int
    examples: list[tuple[bytes, bytes, p.Frame]]  # (sent frame, corrupted, accepted) for each FA
    false_accepts_validated: int = 0  # ... that the field validation lets through too
    false_accepts_to_pc1: int = 0  # ... of those, a message PC1 accepts (PC2->PC1 or both)
    false_accepts_to_pc2: int = 0  # ... of those, a message PC2 accepts (PC1->PC2 or both)
    fa_by_id: dict[str, int] = field(default_factory=dict)  # validated false accepts by name


def run(trials: int, seed: int = 1, pool_size: int = 1000, kind: str = "mixed") -> FuzzResult:
    """Run ``trials`` corrupted-then-clean trials of corruption class ``kind``."""
    corruptor = CORRUPTIONS[kind][0]
    rng = random.Random(seed)
    enc = p.Encoder(first_seq=rng.getrandbits(16))
    pool = []
    for _ in range(pool_size):
        m = random_message(rng)
        seq = enc.next_seq(type(m))
        pool.append((m, seq, enc.encode(m)))
    dec = p.Decoder()
    dec.feed(b"\x00")  # in sync from the start
    rejected = harmless = false_accepts = clean_lost = validated = to_pc1 = to_pc2 = 0
    by_id: dict[str, int] = {}
    examples: list[tuple[bytes, bytes, p.Frame]] = []
    n_bytes = 0
    t0 = time.perf_counter()
    for _ in range(trials):
        src_msg, src_seq, src_frame = pool[rng.randrange(pool_size)]
        clean_msg, clean_seq, clean_frame = pool[rng.randrange(pool_size)]
        bad = corruptor(src_frame, rng)
        data = bad + clean_frame
        n_bytes += len(data)
        out = dec.feed_frames(data)
        if out and out[-1].seq == clean_seq and same(out[-1].msg, clean_msg):
            out.pop()
        else:
            clean_lost += 1
        if not out:
            rejected += 1
        for fr in out:
            if fr.seq == src_seq and same(fr.msg, src_msg):
                harmless += 1
                continue
            false_accepts += 1
            examples.append((src_frame, bad, fr))
            if p.field_error(fr.msg) is None:
                validated += 1
                by_id[fr.msg.NAME] = by_id.get(fr.msg.NAME, 0) + 1
                to_pc1 += fr.msg.DIRECTION != "PC1->PC2"
                to_pc2 += fr.msg.DIRECTION != "PC2->PC1"
    return FuzzResult(
        trials, rejected, harmless, false_accepts, clean_lost, dec.stats(),
        time.perf_counter() - t0, n_bytes, examples, validated, to_pc1, to_pc2, by_id,
    )


def throughput(n_frames: int = 100_000, seed: int = 2) -> dict[str, float]:
    """Decoder speed on a clean stream of random valid frames, MB/s, by read size and mode."""
    rng = random.Random(seed)
    enc = p.Encoder()
    stream = b"".join(enc.encode(random_message(rng)) for _ in range(n_frames))
    out = {}
    for validate in (False, True):
        for chunk in (4096, 64):
            best = math.inf
            for _ in range(3):
                d = p.Decoder(validate=validate)
                t0 = time.perf_counter()
                n = 0
                for i in range(0, len(stream), chunk):
                    n += len(d.feed_frames(stream[i:i + chunk]))
                best = min(best, time.perf_counter() - t0)
                assert n == n_frames
            out[f"{'validating' if validate else 'plain'} {chunk} B reads"] = (
                len(stream) / best / 1e6)
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=float, default=1.0,
                    help="multiply the trial counts (1: 10**6 mixed and garbage, 10**5 others)")
    ap.add_argument("--seed", type=int, default=1)
    args, _ = ap.parse_known_args(argv)
    print("corrupted frame + clean frame per trial; FA = corrupted frame accepted as a frame "
          "never sent")
    print(f"{'class':<13} {'trials':>8} {'rejected':>8} {'harmless':>8} {'clean lost':>10} "
          f"{'FA plain':>8} {'FA valid.':>9} {'->PC1':>6} {'->PC2':>6} {'crc err':>8} "
          f"{'CRC only':>8}")
    results = {}
    for kind, (_, guaranteed) in CORRUPTIONS.items():
        n = int((10**6 if kind in ("mixed", "garbage") else 10**5) * args.scale)
        r = run(max(n, 1), seed=args.seed, kind=kind)
        results[kind] = r
        s = r.stats
        print(f"{kind:<13} {r.trials:>8} {r.corrupted_rejected:>8} {r.corrupted_harmless:>8} "
              f"{r.clean_lost:>10} {r.false_accepts:>8} {r.false_accepts_validated:>9} "
              f"{r.false_accepts_to_pc1:>6} {r.false_accepts_to_pc2:>6} {s.crc_errors:>8} "
              f"{'always' if guaranteed else '':>8}")
    print()
    print("FA plain: accepted by the CRC alone; FA valid.: also passing the field validation "
          "(Decoder(validate=True)); ->PC1 / ->PC2: of those, a message the receiving side "
          "accepts (its direction).")
    print("Expected CRC-16 passes for corruptions the CRC does not catch for certain: "
          "(frames reaching the CRC check) x 2**-16.")
    for kind, r in results.items():
        if r.false_accepts:
            exp = r.stats.crc_errors / 65536
            print(f"  {kind}: {r.false_accepts} plain FA (crc errors {r.stats.crc_errors}, "
                  f"x 2**-16 = {exp:.1f}); validated FA by message: "
                  f"{r.fa_by_id or 'none'}")
            for sent, bad, fr in r.examples[:2]:
                print(f"    sent {sent.hex()}\n    got  {bad.hex()}\n    -> {fr.msg.NAME} "
                      f"seq {fr.seq}: {p.field_error(fr.msg) or 'fields valid'}")
    return {"classes": {k: {"trials": r.trials, "false_accepts": r.false_accepts,
                            "false_accepts_validated": r.false_accepts_validated,
                            "clean_lost": r.clean_lost}
                        for k, r in results.items()}}


if __name__ == "__main__":
    main(sys.argv[1:])
