"""Exact CAN frame lengths against references: CRC check value, a naive stuffer, bounds."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from drive_hil.analysis.bits import (
    crc15,
    fd_nominal_bits,
    fd_worst_case_bits,
    frame_bits,
    nominal_bits,
    stuff_bits,
    worst_case_bits,
)


def test_crc15_check_value() -> None:
    # CRC-15/CAN catalogue check: "123456789" -> 0x059E
    bits = np.unpackbits(np.frombuffer(b"123456789", dtype=np.uint8))[None, :]
    assert int(crc15(bits)[0]) == 0x059E


def naive_stuffed(bits: list[int]) -> list[int]:
    out: list[int] = []
    run, last = 0, None
    for b in bits:
        out.append(b)
        run = run + 1 if b == last else 1
        last = b
        if run == 5:
            out.append(1 - b)
            last, run = 1 - b, 1
    return out


@settings(max_examples=300)
@given(st.lists(st.integers(0, 1), min_size=1, max_size=120))
def test_vectorized_stuffing_equals_a_naive_stuffer(bits: list[int]) -> None:
    got = int(stuff_bits(np.array([bits], dtype=np.uint8))[0])
    stuffed = naive_stuffed(bits)
    assert got == len(stuffed) - len(bits)
    # and the stuffed stream never has six equal bits in a row
    s = "".join(map(str, stuffed))
    assert "000000" not in s and "111111" not in s


def test_known_frame_lengths() -> None:
    # ID 0, DLC 0: the 34-bit stuffed region is SOF + 18 zeros + CRC 0 (15 zeros) = 34 zeros;
    # a stuff bit (a one) after every 5 zeros: 6 stuff bits
    total, _ = frame_bits(np.array([0]), np.zeros((1, 0), dtype=np.uint8))
    assert int(total[0]) == 34 + 6 + 13
    # 8 data bytes of 0x55 under ID 0x555 alternate: few stuff bits, near nominal
    total, _ = frame_bits(np.array([0x555]), np.full((1, 8), 0x55, dtype=np.uint8))
    assert nominal_bits(8) <= int(total[0]) <= nominal_bits(8) + 4


@settings(max_examples=200)
@given(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8), st.booleans())
def test_exact_length_lies_between_nominal_and_worst_case(fid: int, payload: bytes,
                                                          ext: bool) -> None:
    ident = fid | (0x12345 << 11) if ext else fid
    data = np.frombuffer(payload, dtype=np.uint8)[None, :]
    total, fast = frame_bits(np.array([ident]), data, extended=ext)
    assert nominal_bits(len(payload), ext) <= int(total[0]) <= worst_case_bits(len(payload), ext)
    assert int(fast[0]) == 0


@settings(max_examples=100)
@given(st.integers(0, 0x7FF), st.sampled_from([0, 8, 12, 16, 20, 32, 64]), st.randoms())
def test_fd_lengths_between_bounds(fid: int, n: int, rnd) -> None:  # type: ignore[no-untyped-def]
    data = np.array([[rnd.randrange(256) for _ in range(n)]], dtype=np.uint8)
    arb, fast = frame_bits(np.array([fid]), data, fd=True)
    lo, hi = fd_nominal_bits(n), fd_worst_case_bits(n)
    assert lo[0] <= int(arb[0]) <= hi[0]
    assert lo[1] <= int(fast[0]) <= hi[1]
    # without bit-rate switch everything runs at the nominal rate
    arb2, fast2 = frame_bits(np.array([fid]), data, fd=True, brs=np.array([False]))
    assert int(fast2[0]) == 0 and int(arb2[0]) == int(arb[0]) + int(fast[0])
