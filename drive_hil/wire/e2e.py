"""AUTOSAR E2E profile 1 on drive-hil frames: sender counters and the receiver state machine.

The CRC itself (CRC-8 SAE J1850 over both data-id bytes and the payload) is computed by the
maintained ``autosar-e2e`` package (C implementation); this module only keeps the counter
state that AUTOSAR leaves to the application and classifies each received frame with the
E2E status names of the AUTOSAR E2E library (E2E_P01STATUS_*).
"""

from __future__ import annotations

import enum
from typing import Any

from e2e.p01 import e2e_p01_check, e2e_p01_protect

__all__ = ["COUNTER_MODULO", "E2EReceiver", "E2EStatus", "accept", "crc_ok", "protect"]

#: Profile 1 counters run 0..14; 15 is not a valid value.
COUNTER_MODULO = 15


class E2EStatus(enum.IntEnum):
    OK = 0
    REPEATED = 1
    OKSOMELOST = 2
    WRONGSEQUENCE = 3
    WRONGCRC = 4
    NONEWDATA = 5


def protect(buf: bytearray, data_id: int) -> None:
    """Write the profile-1 CRC into byte 0 of ``buf`` (the counter is already encoded)."""
    e2e_p01_protect(buf, data_id, length=len(buf), increment_counter=False)


def crc_ok(data: bytes | bytearray, data_id: int) -> bool:
    # e2e_p01_check insists on a writable buffer, even though it only reads
    buf = data if isinstance(data, bytearray) else bytearray(data)
    return bool(e2e_p01_check(buf, data_id, length=len(buf)))


class E2EReceiver:
    """Per-message receiver state: classifies the counter of each frame whose CRC was checked.

    ``max_delta_counter`` is AUTOSAR's MaxDeltaCounter: a jump of up to that many counts is
    OKSOMELOST (frames were lost but the sequence holds, ``lost`` counts them), a larger one
    WRONGSEQUENCE. A WRONGSEQUENCE frame does not move the reference counter, so one stray
    frame (a wrong counter, a frame delivered late) is detected once and the next regular frame
    is OK again; when the frame after a jump continues the jumped-to counter, the receiver
    resynchronizes on it (after a long gap, as profile 1's resynchronization does).
    """

    __slots__ = ("candidate", "counts", "last_counter", "lost", "max_delta_counter")

    def __init__(self, max_delta_counter: int = 3) -> None:
        if not 1 <= max_delta_counter < COUNTER_MODULO:
            raise ValueError("max_delta_counter must be within 1..14")
        self.max_delta_counter = max_delta_counter
        self.reset()

    def reset(self) -> None:
        self.last_counter: int | None = None
        self.candidate: int | None = None
        self.lost = 0
        self.counts = dict.fromkeys(E2EStatus, 0)

    def check(self, counter: int, crc_valid: bool) -> E2EStatus:
        if not crc_valid or not 0 <= counter < COUNTER_MODULO:
            status = E2EStatus.WRONGCRC
        elif self.last_counter is None:
            status = E2EStatus.OK
            self.last_counter = counter
        else:
            delta = (counter - self.last_counter) % COUNTER_MODULO
            if delta == 0:
                status = E2EStatus.REPEATED
            elif delta == 1:
                status = E2EStatus.OK
            elif delta <= self.max_delta_counter:
                status = E2EStatus.OKSOMELOST
                self.lost += delta - 1
            elif self.candidate is not None and (counter - self.candidate) % COUNTER_MODULO == 1:
                # two frames in sequence after a jump: the sender moved on, resynchronize;
                # the frames skipped before the jump were lost
                status = E2EStatus.OK
                self.lost += (self.candidate - self.last_counter - 1) % COUNTER_MODULO
            else:
                status = E2EStatus.WRONGSEQUENCE
            if status is E2EStatus.WRONGSEQUENCE:
                # the reference counter stays: a single stray frame costs one detection only
                self.candidate = counter
            elif status is not E2EStatus.REPEATED:
                self.last_counter = counter
                self.candidate = None
        self.counts[status] += 1
        return status

    def no_new_data(self) -> None:
        self.counts[E2EStatus.NONEWDATA] += 1

    def summary(self) -> dict[str, int]:
        return {s.name: n for s, n in self.counts.items()}


def accept(checked: tuple[str, Any], receiver: E2EReceiver,
           counter_index: int | None = None) -> tuple[Any, str | None]:
    """A receiver's verdict on one frame: ``(values, None)`` when it passed its codec's checks
    (``checked`` is ``codec.check(data)``) and its E2E sequence is new (OK or OKSOMELOST),
    else ``(None, reason)``: ``wrong_length``, ``wrong_crc``, ``out_of_range`` or
    ``e2e_sequence`` (REPEATED or WRONGSEQUENCE). The E2E state machine sees every frame
    whose counter it can read, and a wrong CRC. ``counter_index``: where E2E_Counter stands in
    a codec's values (:attr:`Codec.counter_index`); a multiplexed codec's values are a dict."""
    reason, values = checked
    if values is None:
        if reason == "wrong_crc":
            receiver.check(0, False)
        return None, reason
    if isinstance(values, dict):
        counter = values["E2E_Counter"]
    elif counter_index is None:
        raise TypeError("accept: counter_index is needed for a codec's values")
    else:
        counter = values[counter_index]
    status = receiver.check(int(counter), True)
    if status is E2EStatus.REPEATED or status is E2EStatus.WRONGSEQUENCE:
        return None, "e2e_sequence"
    return values, None
