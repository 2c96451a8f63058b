"""The classic-against-FD table of docs/timing.md: the seed's loop frames (command, sensor
frames, status and timing every 10 ms) for 1 to 8 axes at five bit-rate settings, by
drive-hil's WCRT analysis (drive_hil.analysis.wcrt). Run: python bench/fd_table.py"""

from __future__ import annotations

from typing import Any

from drive_hil.analysis.wcrt import analyse
from drive_hil.analysis_cli import message_set
from drive_hil.wire.protocol import load_database

FAST = ("VoltageCommand", "SensorSample", "EncoderSample", "PhaseCurrents")
SETTINGS = [("classic", False, 500e3, None), ("classic", False, 1e6, None),
            ("FD", True, 500e3, 2e6), ("FD", True, 1e6, 5e6), ("FD", True, 1e6, 8e6)]


def periods(fd: bool, cp: float) -> dict[str, float]:
    sensors = ("SensorSample",) if fd else ("EncoderSample", "PhaseCurrents")
    return {"VoltageCommand": cp, **dict.fromkeys(sensors, cp), "EmulatorStatus": 0.01,
            "EmulatorTiming": 0.01}


def run(fd: bool, br: float, dbr: float | None, axes: int, cp: float) -> dict[str, Any]:
    db = load_database(None, "fd" if fd else "classic")
    return analyse(message_set(db, axes, 0.0, periods(fd, cp)), br,
                   data_bitrate=dbr if fd else None)


def shortest(fd: bool, br: float, dbr: float | None, axes: int) -> float | None:
    """The shortest control period (10 us steps) at which every frame meets its period."""
    cp = 20e-6
    while cp < 0.02:
        if run(fd, br, dbr, axes, cp)["schedulable"]:
            return cp
        cp = round(cp + 10e-6, 9)
    return None


def main() -> None:
    print("| contract | bit rates | axes | utilization at 0.1 ms | shortest schedulable period |")
    print("|---|---|---|---|---|")
    for name, fd, br, dbr in SETTINGS:
        for axes in (1, 2, 4, 8):
            r = run(fd, br, dbr, axes, 1e-4)
            s = shortest(fd, br, dbr, axes)
            rates = f"{br / 1e3:.0f} k" + (f" / {dbr / 1e6:g} M" if dbr else "")
            period = f"{s * 1e3:.2f} ms" if s else "none below 20 ms"
            print(f"| {name} | {rates} | {axes} | {r['utilization']:.2f} | {period} |")


if __name__ == "__main__":
    main()
