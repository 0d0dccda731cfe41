"""Segway RMP codec rate: encode 0x413 and decode the 0x400–0x407 cycle, against raw struct in the same run."""

from __future__ import annotations

import struct
import time
from collections.abc import Callable

from sarmesh.agents.segway import codec
from sarmesh.agents.segway.sim import PowerbaseSim


def rate(fn: Callable[[], object], n: int) -> float:
    best = 0.0
    for _ in range(3):  # best of three: the machine is shared
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = max(best, n / (time.perf_counter() - t0))
    return best


def main() -> None:
    n = 50_000
    pack = struct.Struct(">hhHH").pack
    base_enc = rate(lambda: pack(332, -100, 0, 0), n)
    enc = rate(lambda: codec.MotionCommand(332, -100).encode(), n)
    enc_si = rate(lambda: codec.encode_motion(1.0, -0.2), n)

    sim = PowerbaseSim()
    sim.on_frame(0x413, codec.encode_motion(0.7, 0.3), 0.0)
    sim.advance(0.5)
    frames = sim.status_cycle()
    unpack = struct.Struct(">hhhh").unpack

    def raw_cycle() -> None:
        for _, data in frames:
            unpack(data)

    asm = codec.StatusCycleAssembler()

    def our_cycle() -> None:
        for aid, data in frames:
            asm.feed(codec.decode_frame(aid, data))  # type: ignore[arg-type]

    m = n // 8
    base_dec = rate(raw_cycle, m)
    dec = rate(our_cycle, m)
    print(f"encode 0x413 (counts):     {enc:>12,.0f} frames/s   struct.pack baseline {base_enc:>12,.0f}/s")
    print(f"encode 0x413 (m/s, rad/s): {enc_si:>12,.0f} frames/s")
    print(f"decode+assemble cycle:     {dec * 8:>12,.0f} frames/s   struct.unpack baseline {base_dec * 8:>12,.0f}/s")
    print(f"ratio encode ours/baseline: {enc / base_enc:.3f}")
    print(f"ratio decode ours/baseline: {dec / base_dec:.3f}")
    need = 2 * 9 * 100  # RMP 400: two bases, ~9 frames per 10 ms cycle
    print(f"headroom: decode {dec * 8 / need:,.0f}x the RMP 400's {need} frames/s")


if __name__ == "__main__":
    main()
