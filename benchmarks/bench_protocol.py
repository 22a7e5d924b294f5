"""Benchmark: the protocol decoder against corrupted frames, by class of corruption.

Each trial feeds the decoder one corrupted frame followed by one clean frame. The decoder must
return the clean frame (resynchronisation) and, if it accepts the corrupted one at all, exactly
the frame before corruption (e.g. an extra 0x00 next to a delimiter is harmless). Anything else
accepted is a *false accept*. Every false accept of the plain decoder is also checked against
the field validation (:func:`dozervision.link.protocol.field_error`, what ``Decoder(validate=True)``
adds, used by the link and sim-pc1) and against the direction the receiving side expects.

Classes (``body`` = the CRC-protected msg_id..crc32 before COBS; ``wire`` = the COBS bytes
between the delimiters, code bytes included):

=============  =================================================================  ==========
class          corruption                                                         CRC-32C
=============  =================================================================  ==========
body-bit1..5   1 to 5 flipped bits in the body (Hamming distance 6)               always
body-burst32   one burst of 2..32 bits (first and last flipped) in the body       always
wire-bit1..3   1, 2 or 3 flipped bits on the wire (a COBS code byte moves zeros)  usually
wire-burst32   one burst of 2..32 bits on the wire                                usually
drop / insert  one byte deleted / one random byte inserted (delimiters included)  usually
garbage        a frame-shaped random body: known id, right length, random rest    2**-32
noise          random non-zero bytes of random length 1..60                       usually
mixed          1 (80 %) or 2-4 substitutions / bit flips / insertions / deletions  usually
=============  =================================================================  ==========

Then the line's budget (POSE + PROFILE per tracker frame) and the decoder's throughput on a
clean stream (median of 5, as the machine is, and with every other core kept busy by another
process).

    python benchmarks/bench_protocol.py                     # 10**6 trials in all (make bench)
    python benchmarks/bench_protocol.py --trials 10000000   # the full 10**7 (about 4 minutes)

The trials are split over the classes in proportion 10 (mixed, garbage) to 1 (each other).
tests/test_protocol.py runs :func:`run` (the mixed class) with 10**5 trials;
benchmarks/bench_link.py reports the decoder's throughput too (:func:`throughput`).
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import os
import random
import statistics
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
        return _random_pose(rng)
    if k == 2:
        return _random_profile(rng)
    if k == 3:
        return p.StepReq(rng.getrandbits(16), rng.randrange(276), rng.randrange(-4000, 4000))
    if k == 4:
        return p.StepDone(
            rng.getrandbits(16), rng.randrange(276), rng.choice(list(p.StepStatus)),
            rng.randrange(-4000, 4000),
        )
    if k == 5:
        if rng.random() < 0.5:
            return p.ScanCtrl(rng.getrandbits(16), rng.choice(list(p.ScanCommand)))
        frames = rng.randrange(1, 400)
        return p.ScanCtrl.hw_trigger_start(
            rng.getrandbits(16), start_position_usteps=rng.randrange(-4000, 4000),
            dark_frames=rng.randrange(3), frames=frames, coarse_frames=rng.randrange(frames + 1),
            coarse_step_usteps=rng.randrange(1, 5), fine_step_usteps=rng.randrange(1, 3),
            frame_period_ms=rng.randrange(20, 200), exposure_us=rng.randrange(100, 20000))
    return p.Nack(rng.choice(sorted(p.MESSAGES)), rng.getrandbits(16),
                  rng.choice(list(p.NackReason)))


def _random_pose(rng: random.Random) -> p.Pose:
    """A tracked, reacquired (v_b NaN) or lost POSE; half of the tracked ones with heights."""
    if rng.random() < 0.1:
        return p.Pose.lost(rng.getrandbits(48), rng.getrandbits(16), rng.getrandbits(20))
    status = rng.choice([p.PoseStatus.TRACKED, p.PoseStatus.REACQUIRED])
    heights: tuple[float, float, float, p.HeightStatus] = (
        math.nan, math.nan, math.nan, p.HeightStatus.UNKNOWN)
    if rng.random() < 0.5:
        heights = (rng.uniform(185, 195), rng.uniform(185, 195), rng.uniform(-5, 5),
                   rng.choice([p.HeightStatus.ASSUMED, p.HeightStatus.MEASURED]))
    v_b = math.nan if status == p.PoseStatus.REACQUIRED else rng.uniform(-300, 300)
    return p.Pose(
        rng.getrandbits(48), rng.getrandbits(16), rng.getrandbits(20), rng.uniform(0, 1200),
        rng.uniform(0, 500), rng.uniform(0, 1200), rng.uniform(0, 500), rng.uniform(-180, 180),
        v_b, rng.uniform(0, 1400), status, *heights,
    )


def _random_profile(rng: random.Random) -> p.Profile:
    """A PROFILE with 90 % of its variables known, the others sparse, past the edge or
    without a reason."""
    heights, sparse, edge = {}, [], []
    for name in p.PROFILE_VARIABLES:
        r = rng.random()
        if r < 0.9:
            heights[name] = rng.uniform(-5, 40)
        elif r < 0.94:
            sparse.append(name)
        elif r < 0.97:
            edge.append(name)
    return p.Profile.from_heights(rng.getrandbits(20), rng.getrandbits(48), sparse=sparse,
                                  past_edge=edge, **heights)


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


def _burst32(rng: random.Random, n_bits: int) -> list[int]:
    length = rng.randint(2, 32)
    start = rng.randrange(n_bits - length + 1)
    inner = [start + i for i in range(1, length - 1) if rng.random() < 0.5]
    return [start, start + length - 1, *inner]


def _k_bits(k: int) -> Callable[[random.Random, int], list[int]]:
    return lambda r, n: _bits(r, n, k)


#: name -> (corruptor, guaranteed detected by CRC-32C alone)
CORRUPTIONS: dict[str, tuple[Callable[[bytes, random.Random], bytes], bool]] = {
    **{f"body-bit{k}": (_on_body(_k_bits(k)), True) for k in range(1, 6)},
    "body-burst32": (_on_body(_burst32), True),
    **{f"wire-bit{k}": (_on_wire(_k_bits(k)), False) for k in range(1, 4)},
    "wire-burst32": (_on_wire(_burst32), False),
    "drop": (_drop, False),
    "insert": (_insert, False),
    "garbage": (_garbage, False),
    "noise": (_noise, False),
    "mixed": (corrupt, False),
}
#: share of the trials of each class (out of their sum)
WEIGHTS = {kind: 10 if kind in ("mixed", "garbage") else 1 for kind in CORRUPTIONS}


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


def throughput(n_frames: int = 100_000, seed: int = 2, repeats: int = 5) -> dict[str, float]:
    """Decoder speed on a clean stream of random valid frames, MB/s, by read size and mode:
    the median of ``repeats`` runs."""
    rng = random.Random(seed)
    enc = p.Encoder()
    stream = b"".join(enc.encode(random_message(rng)) for _ in range(n_frames))
    out = {}
    for validate in (False, True):
        for chunk in (4096, 64):
            times = []
            for _ in range(repeats):
                d = p.Decoder(validate=validate)
                t0 = time.perf_counter()
                n = 0
                for i in range(0, len(stream), chunk):
                    n += len(d.feed_frames(stream[i:i + chunk]))
                times.append(time.perf_counter() - t0)
                assert n == n_frames
            out[f"{'validating' if validate else 'plain'} {chunk} B reads"] = (
                len(stream) / statistics.median(times) / 1e6)
    return out


def _spin(seconds: float) -> None:
    t_end = time.monotonic() + seconds
    x = 0
    while time.monotonic() < t_end:
        for i in range(10000):
            x += i * i


def throughput_busy(n_frames: int = 50_000) -> dict[str, float]:
    """:func:`throughput` while every other core is kept busy by a process running pure Python
    (one on a 2-core machine), on top of whatever else the machine runs."""
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_spin, args=(120.0,), daemon=True)
             for _ in range(max(1, (os.cpu_count() or 1) - 1))]
    for pr in procs:
        pr.start()
    try:
        time.sleep(0.5)
        return throughput(n_frames)
    finally:
        for pr in procs:
            pr.terminate()
            pr.join()


def line_budget(rate_hz: float = 16.0) -> dict[str, float]:
    """Share of the 115200-baud line taken by one POSE and one PROFILE per tracker frame at
    ``rate_hz``, alone and with PC2's heartbeats (worst-case frame sizes)."""
    line = p.BAUD / p.BITS_PER_BYTE_8N1
    pp = (p.frame_size(p.Pose) + p.frame_size(p.Profile)) * rate_hz
    hb = p.frame_size(p.Heartbeat) * p.HEARTBEAT_HZ
    return {"pose_profile": pp / line, "with_heartbeats": (pp + hb) / line,
            "bytes_per_s": pp, "line_bytes_per_s": line}


def _counts(total: int) -> dict[str, int]:
    """``total`` trials split over the classes by :data:`WEIGHTS` (the rest to "mixed")."""
    parts = sum(WEIGHTS.values())
    counts = {kind: max(1, total * w // parts) for kind, w in WEIGHTS.items()}
    counts["mixed"] += max(0, total - sum(counts.values()))
    return counts


def _print_false_accepts(results: dict[str, FuzzResult]) -> None:
    for kind, r in results.items():
        if r.false_accepts:
            print(f"  {kind}: {r.false_accepts} plain FA (crc errors {r.stats.crc_errors}, "
                  f"x 2**-32 = {r.stats.crc_errors / 2**32:.2g}); validated FA by message: "
                  f"{r.fa_by_id or 'none'}")
            for sent, bad, fr in r.examples[:2]:
                print(f"    sent {sent.hex()}\n    got  {bad.hex()}\n    -> {fr.msg.NAME} "
                      f"seq {fr.seq}: {p.field_error(fr.msg) or 'fields valid'}")


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=10**6,
                    help="corrupted frames in all classes together (default 10**6; "
                         "10**7 for the full run)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-busy", action="store_true",
                    help="skip the throughput with the other cores busy")
    args, _ = ap.parse_known_args(argv)
    t_start = time.perf_counter()
    print("corrupted frame + clean frame per trial; FA = corrupted frame accepted as a frame "
          "never sent")
    print(f"{'class':<13} {'trials':>8} {'rejected':>8} {'harmless':>8} {'clean lost':>10} "
          f"{'FA plain':>8} {'FA valid.':>9} {'->PC1':>6} {'->PC2':>6} {'crc err':>8} "
          f"{'CRC only':>8}")
    results = {}
    for kind, n in _counts(args.trials).items():
        r = run(n, seed=args.seed, kind=kind)
        results[kind] = r
        s = r.stats
        print(f"{kind:<13} {r.trials:>8} {r.corrupted_rejected:>8} {r.corrupted_harmless:>8} "
              f"{r.clean_lost:>10} {r.false_accepts:>8} {r.false_accepts_validated:>9} "
              f"{r.false_accepts_to_pc1:>6} {r.false_accepts_to_pc2:>6} {s.crc_errors:>8} "
              f"{'always' if CORRUPTIONS[kind][1] else '':>8}")
    total = sum(r.trials for r in results.values())
    fa = sum(r.false_accepts for r in results.values())
    fa_valid = sum(r.false_accepts_validated for r in results.values())
    lost = sum(r.clean_lost for r in results.values())
    crc_checked = sum(r.stats.crc_errors for r in results.values())
    print(f"{'all':<13} {total:>8}  => {fa} corrupted frames accepted by the CRC alone, "
          f"{fa_valid} with the field checks, {lost} clean frames lost "
          f"({time.perf_counter() - t_start:.0f} s)")
    print(f"FA plain: accepted by the CRC alone; FA valid.: also passing the field validation "
          f"(Decoder(validate=True)); ->PC1 / ->PC2: of those, a message the receiving side "
          f"accepts (its direction). {crc_checked} corrupted frames reached the CRC check: "
          f"expected CRC-32C passes {crc_checked / 2**32:.2g} (x 2**-32).")
    _print_false_accepts(results)
    budget = line_budget()
    print(f"line budget at 16 Hz: POSE {p.frame_size(p.Pose)} B + PROFILE "
          f"{p.frame_size(p.Profile)} B per frame = {budget['bytes_per_s']:.0f} B/s, "
          f"{budget['pose_profile']:.1%} of the line (need < 20 %); with PC2's heartbeats "
          f"{budget['with_heartbeats']:.1%}")
    tp = {"as is": throughput(50_000)}
    if not args.no_busy:
        tp["busy"] = throughput_busy(50_000)
    print("decoder throughput, clean stream of random valid frames, median of 5 (need "
          ">= 1.5 MB/s):")
    for where, d in tp.items():
        print(f"  {where + ':':<7} " + ", ".join(f"{k} {v:.2f} MB/s" for k, v in d.items()))
    return {"trials": total, "false_accepts": fa, "false_accepts_validated": fa_valid,
            "clean_lost": lost, "line_budget": budget, "throughput_mb_s": tp,
            "classes": {k: {"trials": r.trials, "false_accepts": r.false_accepts,
                            "false_accepts_validated": r.false_accepts_validated,
                            "clean_lost": r.clean_lost}
                        for k, r in results.items()}}


if __name__ == "__main__":
    main(sys.argv[1:])
