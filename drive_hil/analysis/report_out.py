"""Plots and a markdown summary of an analysis (``drive-hil analyze --out DIR``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from drive_hil.analysis.logs import FrameArrays


def write_outputs(res: dict[str, Any], fr: FrameArrays, db: Any, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    hist = res.get("latency_histogram")
    if hist:
        fig, ax = plt.subplots(figsize=(7, 4))
        e = np.asarray(hist["edges_us"])
        ax.bar(e[:-1], hist["counts"], width=np.diff(e), align="edge")
        ax.axvline(res["deadline_s"] * 1e6, color="C3", ls="--", label="deadline")
        ax.set_xlabel("sensor frame to answering command [us]")
        ax.set_ylabel("count")
        ax.set_title("latency")
        ax.legend()
        paths.append(_save(fig, plt, out / "latency_histogram.png"))
    fig, ax = plt.subplots(figsize=(8, 4.5))
    t0 = float(fr.t.min()) if len(fr) else 0.0
    for name, m in res["messages"].items():
        sel = fr.id == m["id"]
        ts = np.sort(fr.t[sel])
        if ts.size > 1:
            ax.plot(ts[1:] - t0, np.diff(ts) * 1e3, ".", ms=2, label=name)
    ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("cycle time [ms]")
    ax.set_title("cycle time per message")
    ax.legend(fontsize=7, markerscale=4)
    paths.append(_save(fig, plt, out / "cycle_times.png"))
    win = res.get("bus_load_windows")
    if win:
        fig, ax = plt.subplots(figsize=(8, 3.5))
        ax.step(win["t_s"], np.asarray(win["load"]) * 100, where="post")
        ax.axhline(100, color="C3", ls="--")
        ax.set_xlabel("time [s]")
        ax.set_ylabel(f"bus load at {res['bitrate'] / 1e3:.0f} kbit/s [%]")
        ax.set_title(f"exact bus load per {win['window_s'] * 1e3:.0f} ms")
        paths.append(_save(fig, plt, out / "bus_load.png"))
    (out / "summary.md").write_text(summary_markdown(res))
    paths.append(out / "summary.md")
    return paths


def _save(fig: Any, plt: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _f(v: Any, fmt: str = ".4g") -> str:
    return "n/a" if v is None else format(v, fmt)


def summary_markdown(res: dict[str, Any]) -> str:
    bl = res["bus_load"]
    lat = res["latency_us"]
    lines = [
        "# CAN log analysis", "",
        f"{res['frames']} frames over {_f(res['duration_s'])} s at "
        f"{res['bitrate'] / 1e3:.0f} kbit/s.", "",
        "| bus load | fraction |", "|---|---|",
        f"| exact (actual stuff bits) | {_f(bl['exact'])} |",
        f"| nominal (no stuff bits) | {_f(bl['nominal'])} |",
        f"| worst case (max stuff bits) | {_f(bl['worst_case'])} |",
        f"| highest 100 ms window, exact | {_f(bl.get('max_window'))} |", "",
        f"Latency (PhaseCurrents k to VoltageCommand answering k): p50 {_f(lat['p50'], '.1f')} us, "
        f"p99 {_f(lat['p99'], '.1f')} us, max {_f(lat['max'], '.1f')} us; "
        f"{res['deadline_misses']} above the {res['deadline_s'] * 1e6:.0f} us deadline.", "",
        "| message | count | cycle mean [ms] | p99 [ms] | max [ms] | expected [ms] | violations "
        "| E2E ok / errors | measured worst response [us] | WCRT bound [us] |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m in res["messages"].items():
        c = m["cycle_time_s"]
        e2e = m.get("e2e") or {}
        errors = sum(e2e.get(k, 0) for k in ("WRONGCRC", "WRONGSEQUENCE", "REPEATED"))
        w = m.get("wcrt") or {}
        flag = " **above bound**" if w.get("exceeds_bound") else ""
        lines.append(
            f"| {name} | {m['count']} | {_f(c['mean'] and c['mean'] * 1e3)} | "
            f"{_f(c['p99'] and c['p99'] * 1e3)} | {_f(c['max'] and c['max'] * 1e3)} | "
            f"{_f(m['expected_cycle_s'] and m['expected_cycle_s'] * 1e3)} | "
            f"{_f(m['cycle_violations'])} | {e2e.get('OK', 'n/a')} / {errors} | "
            f"{_f(w.get('measured_s') and w['measured_s'] * 1e6, '.1f')} | "
            f"{_f(w.get('bound_s') and w['bound_s'] * 1e6, '.1f')}{flag} |")
    if res.get("unknown_ids"):
        lines += ["", "Unknown IDs: " + ", ".join(f"{k} ({v})" for k, v in
                                                   res["unknown_ids"].items())]
    return "\n".join(lines) + "\n"
