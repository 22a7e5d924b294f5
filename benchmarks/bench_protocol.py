"""Fuzz the serial protocol decoder with random corruptions and print the counts.

Each trial feeds the decoder one corrupted frame followed by one clean frame. A corruption is
one or (in 20 % of the trials) 2-4 random byte substitutions, bit flips, insertions or
deletions anywhere in the frame, delimiters included. Per trial the decoder must return the
clean frame (resynchronisation) and, if it accepts the corrupted one at all, exactly the frame
before corruption (e.g. an extra 0x00 next to a delimiter is harmless). Anything else accepted
is a *false accept*.

    python benchmarks/protocol_fuzz.py            # 10**6 trials
    python benchmarks/protocol_fuzz.py -n 100000 --seed 3

tests/test_protocol.py runs :func:`run` with 10**5 trials.
"""

from __future__ import annotations

import argparse
import math
import random
import sys
import time
from dataclasses import dataclass
from pathlib import Path

try:
    from dozervision import protocol as p
except ImportError:  # run from a checkout without installing
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from dozervision import protocol as p


def random_message(rng: random.Random) -> p.Message:
    """A random message of a random type, with plausible values (a few NaN/lost)."""

    def f(lo: float, hi: float) -> float:
        return rng.uniform(lo, hi)

    k = rng.randrange(7)
    if k == 0:
        return p.Heartbeat(
            p.PROTOCOL_VERSION, rng.choice(list(p.Node)), rng.choice(list(p.RigState)),
            rng.getrandbits(32), rng.getrandbits(rng.randrange(1, 33)),
            rng.getrandbits(rng.randrange(1, 33)), rng.getrandbits(32),
            rng.randrange(-(1 << 20), 1 << 20), rng.randrange(-1, 400),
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
    return p.Nack(rng.randrange(1, 8), rng.getrandbits(16), rng.choice(list(p.NackReason)))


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


def same(a: p.Message, b: p.Message) -> bool:
    """Same message type and the same bytes on the wire (NaN == NaN)."""
    return type(a) is type(b) and (a == b or a.pack() == b.pack())


@dataclass
class FuzzResult:
    trials: int
    corrupted_rejected: int  # corrupted frame not accepted (the normal outcome)
    corrupted_harmless: int  # corrupted frame accepted and identical to what was sent
    false_accepts: int  # accepted frame that was never sent
    clean_lost: int  # clean frame after a corrupted one not recovered
    stats: p.DecoderStats
    seconds: float
    bytes_fed: int
    examples: list[tuple[bytes, bytes, p.Frame]]  # (sent frame, corrupted, accepted) for each FA


def run(trials: int, seed: int = 1, pool_size: int = 1000) -> FuzzResult:
    """Run ``trials`` corrupted-then-clean trials with a fixed ``seed``."""
    rng = random.Random(seed)
    enc = p.Encoder(first_seq=rng.getrandbits(16))
    pool = []
    for _ in range(pool_size):
        m = random_message(rng)
        seq = enc.next_seq(type(m))
        pool.append((m, seq, enc.encode(m)))
    dec = p.Decoder()
    dec.feed(b"\x00")  # in sync from the start
    rejected = harmless = false_accepts = clean_lost = 0
    examples: list[tuple[bytes, bytes, p.Frame]] = []
    n_bytes = 0
    t0 = time.perf_counter()
    for _ in range(trials):
        src_msg, src_seq, src_frame = pool[rng.randrange(pool_size)]
        clean_msg, clean_seq, clean_frame = pool[rng.randrange(pool_size)]
        bad = corrupt(src_frame, rng)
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
            else:
                false_accepts += 1
                examples.append((src_frame, bad, fr))
    return FuzzResult(
        trials, rejected, harmless, false_accepts, clean_lost, dec.stats(),
        time.perf_counter() - t0, n_bytes, examples,
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-n", "--trials", type=int, default=10**6)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    r = run(args.trials, args.seed)
    s = r.stats
    print(f"trials (corrupted frame + clean frame): {r.trials}")
    print(f"corrupted frames rejected:              {r.corrupted_rejected}")
    print(f"corrupted frames harmless (identical):  {r.corrupted_harmless}")
    print(f"FALSE ACCEPTS (never-sent frames):      {r.false_accepts}")
    print(f"clean frames lost:                      {r.clean_lost}")
    print(
        f"decoder: frames_ok={s.frames_ok} crc_errors={s.crc_errors} "
        f"length_errors={s.length_errors} unknown_ids={s.unknown_ids} "
        f"cobs_errors={s.cobs_errors} bytes_discarded={s.bytes_discarded}"
    )
    # Errors of <= 3 bits or one burst <= 16 bits are always caught by the CRC; only the rest
    # (multi-byte patterns, e.g. from a corrupted COBS code byte) get through with 2**-16.
    print(f"expected false accepts < {s.crc_errors / 65536:.2f} "
          f"(crc_errors * 2**-16; single-byte errors are always detected)")
    for sent, bad, fr in r.examples[:10]:
        print(f"  false accept: sent {sent.hex()}\n    corrupted {bad.hex()}\n    decoded {fr}")
    mb_s = r.bytes_fed / r.seconds / 1e6 if r.seconds > 0 else math.inf
    print(f"time {r.seconds:.1f} s, {mb_s:.2f} MB/s including corruption")
    return 1 if r.false_accepts or r.clean_lost else 0


if __name__ == "__main__":
    sys.exit(main())
