"""Exact CAN frame lengths on the wire, vectorized over frames.

Classic CAN (ISO 11898-1): bit stuffing applies from SOF to the end of the CRC sequence; a
stuff bit follows every run of 5 equal bits, and counts in the next run. The CRC-15
(polynomial 0x4599) covers SOF to the end of the data field, so the exact number of stuff bits
needs the CRC of each frame's actual bits; both are computed here column by column over a bit
matrix (one row per frame). Then come the CRC delimiter, ACK slot, ACK delimiter, 7 EOF bits
and 3 bits of intermission (13 bits, never stuffed).

    base (11-bit id):     SOF, ID[11], RTR, IDE, r0, DLC[4], data, CRC[15]: 34 + 8n bits
    extended (29-bit id): SOF, ID[11], SRR, IDE, ID[18], RTR, r1, r0, DLC[4], data, CRC[15]:
                          54 + 8n bits

CAN FD: dynamic stuffing covers SOF to the end of the data field; the stuff count (3 bits Gray
code + parity) and the CRC (17 bits up to 16 data bytes, else 21) carry *fixed* stuff bits,
one before the stuff count and one after every 4 bits, whatever their values, so their length
does not depend on the CRC value. Bits from BRS to the CRC delimiter run at the data bitrate
when BRS is set.

Nominal: no stuff bits. Worst case (Davis et al. 2007, eq. 1): 8n + g + 13 + floor((g + 8n - 1)/4)
with g = 34 (base) or 54 (extended) for classic frames.
"""

from __future__ import annotations

import numpy as np

FD_DLC = {9: 12, 10: 16, 11: 20, 12: 24, 13: 32, 14: 48, 15: 64}
TRAILER_BITS = 13  # CRC delimiter, ACK slot, ACK delimiter, EOF 7, intermission 3


def len_to_dlc(n: int) -> int:
    if n <= 8:
        return n
    for dlc, size in FD_DLC.items():
        if size >= n:
            return dlc
    raise ValueError(f"payload of {n} bytes is too long for CAN FD")


def _bits_of(values: np.ndarray, width: int) -> np.ndarray:
    """(N,) ints -> (N, width) bit matrix, most significant bit first."""
    shifts = np.arange(width - 1, -1, -1, dtype=np.uint64)
    return ((values.astype(np.uint64)[:, None] >> shifts) & np.uint64(1)).astype(np.uint8)


def _data_bits(data: np.ndarray) -> np.ndarray:
    """(N, n) bytes -> (N, 8n) bits, each byte most significant bit first."""
    if data.shape[1] == 0:
        return np.zeros((data.shape[0], 0), dtype=np.uint8)
    return np.unpackbits(data.astype(np.uint8), axis=1)


def crc15(bits: np.ndarray) -> np.ndarray:
    """CAN CRC-15 (poly 0x4599, init 0) of each row of a bit matrix -> (N,) ints."""
    crc = np.zeros(bits.shape[0], dtype=np.uint32)
    for col in range(bits.shape[1]):
        nxt = (bits[:, col].astype(np.uint32) ^ ((crc >> 14) & 1)).astype(bool)
        crc = ((crc << 1) & 0x7FFF).astype(np.uint32)
        crc[nxt] ^= np.uint32(0x4599)
    return crc


def stuff_bits(bits: np.ndarray) -> np.ndarray:
    """Stuff bits a transmitter inserts into each row (after 5 equal bits, inserted bits count)."""
    n = bits.shape[0]
    count = np.zeros(n, dtype=np.int64)
    if bits.shape[1] == 0:
        return count
    last = bits[:, 0].astype(np.int8)
    run = np.ones(n, dtype=np.int64)
    for col in range(1, bits.shape[1]):
        b = bits[:, col].astype(np.int8)
        same = b == last
        run = np.where(same, run + 1, 1)
        last = b
        stuffed = run == 5
        # the stuff bit is the complement: it starts a new run of length 1 of the other value
        count += stuffed
        last = np.where(stuffed, 1 - b, last)
        run = np.where(stuffed, 1, run)
    return count


def _header_bits(ids: np.ndarray, extended: bool, dlc: np.ndarray, fd: bool,
                 brs: np.ndarray | None) -> np.ndarray:
    n = ids.shape[0]
    z = np.zeros((n, 1), dtype=np.uint8)
    one = np.ones((n, 1), dtype=np.uint8)
    sof = z
    if extended:
        base = _bits_of(ids >> 18, 11)
        ext = _bits_of(ids & 0x3FFFF, 18)
        head = [sof, base, one, one, ext]  # SRR = 1, IDE = 1
        head += [z, z, z] if not fd else [z, one, z]  # RTR r1 r0 | RRS FDF res
    else:
        head = [sof, _bits_of(ids, 11), z, z]  # RTR/RRS = 0, IDE = 0
        head += [z] if not fd else [one, z]  # r0 | FDF, res
    if fd:
        b = (brs if brs is not None else np.ones(n, dtype=bool)).astype(np.uint8)[:, None]
        head += [b, z]  # BRS, ESI
    head.append(_bits_of(dlc, 4))
    return np.concatenate(head, axis=1)


def frame_bits(ids: np.ndarray, data: np.ndarray, extended: bool = False, fd: bool = False,
               brs: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Exact lengths of frames that share one format and payload length.

    ``data`` is (N, n) uint8. Returns (bits at the nominal rate, bits at the data rate); for
    classic frames the second is all zero.
    """
    n = data.shape[1]
    dlc = np.full(ids.shape[0], len_to_dlc(n), dtype=np.int64)
    head = _header_bits(ids, extended, dlc, fd, brs)
    payload = _data_bits(data)
    body = np.concatenate([head, payload], axis=1)
    if not fd:
        crc = _bits_of(crc15(body), 15)
        stuffed_region = np.concatenate([body, crc], axis=1)
        total = stuffed_region.shape[1] + stuff_bits(stuffed_region) + TRAILER_BITS
        return total, np.zeros_like(total)
    n_head = head.shape[1]
    arb_bits = n_head - 4 - 1  # SOF .. BRS; ESI and DLC follow in the data phase
    dyn_arb = stuff_bits(body[:, :arb_bits])
    dyn_data = stuff_bits(body) - dyn_arb  # stuffing of a prefix does not depend on the rest
    crc_len = 17 if n <= 16 else 21
    fixed_field = 4 + crc_len  # stuff count (Gray code + parity) and CRC
    fixed_stuff = 1 + fixed_field // 4  # one before the stuff count, one after every 4 bits
    data_phase = 5 + 8 * n + dyn_data + fixed_field + fixed_stuff + 1  # .. CRC delimiter
    arb = arb_bits + dyn_arb + (TRAILER_BITS - 1)  # plus ACK, ACK delimiter, EOF, IFS
    use_brs = brs if brs is not None else np.ones(ids.shape[0], dtype=bool)
    nominal_part = np.where(use_brs, arb, arb + data_phase)
    data_part = np.where(use_brs, data_phase, 0)
    return nominal_part.astype(np.int64), data_part.astype(np.int64)


def nominal_bits(n_bytes: int, extended: bool = False) -> int:
    """Classic frame without stuff bits."""
    g = 54 if extended else 34
    return g + 8 * n_bytes + TRAILER_BITS


def worst_case_bits(n_bytes: int, extended: bool = False) -> int:
    """Classic frame with the most stuff bits possible (Davis et al. 2007, eq. 1)."""
    g = 54 if extended else 34
    return 8 * n_bytes + g + TRAILER_BITS + (g + 8 * n_bytes - 1) // 4


def fd_nominal_bits(n_bytes: int, extended: bool = False) -> tuple[int, int]:
    """CAN FD frame with BRS, no dynamic stuff bits: (nominal-rate bits, data-rate bits)."""
    arb = 36 if extended else 17  # SOF .. BRS
    crc_len = 17 if n_bytes <= 16 else 21
    fixed_field = 4 + crc_len
    data_phase = 5 + 8 * n_bytes + fixed_field + 1 + fixed_field // 4 + 1
    return arb + TRAILER_BITS - 1, data_phase


def fd_worst_case_bits(n_bytes: int, extended: bool = False) -> tuple[int, int]:
    """As :func:`fd_nominal_bits` with the most dynamic stuff bits (SOF to end of data)."""
    arb, data = fd_nominal_bits(n_bytes, extended)
    arb_region = 36 if extended else 17
    region = arb_region + 5 + 8 * n_bytes
    arb_stuff = (arb_region - 1) // 4
    return arb + arb_stuff, data + (region - 1) // 4 - arb_stuff
