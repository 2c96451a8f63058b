"""Revised CAN schedulability analysis against the worked example of Davis et al. (2007)."""

from __future__ import annotations

import pytest

from drive_hil.analysis.wcrt import WcrtMessage, analyse, frame_time_s


def test_davis_2007_three_message_example() -> None:
    """Section 3 of the paper: 125 kbit/s, every frame 1 ms, periods 2.5, 3.5, 3.5 ms.
    The original analysis gives R_C = 3 ms; the revised one finds that the second instance
    in C's busy period (7 ms long, so 2 instances) responds in 3.5 ms."""
    ms = 1e-3
    msgs = [WcrtMessage("A", 1, 8, 2.5 * ms, c_s=1 * ms),
            WcrtMessage("B", 2, 8, 3.5 * ms, c_s=1 * ms),
            WcrtMessage("C", 3, 8, 3.5 * ms, c_s=1 * ms)]
    res = analyse(msgs, bitrate=125_000)
    r = {n: v["wcrt_s"] for n, v in res["messages"].items()}
    assert r["A"] == pytest.approx(2 * ms)
    assert r["B"] == pytest.approx(3 * ms)
    assert r["C"] == pytest.approx(3.5 * ms)
    assert res["schedulable"] is True
    assert res["utilization"] == pytest.approx(1 / 2.5 + 2 / 3.5)
    # with a 3.4 ms deadline C misses: the second instance is what the old analysis missed
    tight = analyse([*msgs[:2], WcrtMessage("C", 3, 8, 3.5 * ms, deadline_s=3.4 * ms,
                                            c_s=1 * ms)], bitrate=125_000)
    assert tight["schedulable"] is False and tight["messages"]["C"]["schedulable"] is False


def test_overloaded_set_is_unschedulable_without_iterating() -> None:
    msgs = [WcrtMessage(f"m{i}", i, 8, 1e-4) for i in range(5)]  # 5 x 135 bits per 100 us
    res = analyse(msgs, bitrate=1_000_000)
    assert res["utilization"] > 1.0
    assert res["schedulable"] is False
    assert all(v["wcrt_s"] is None for v in res["messages"].values())


def test_worst_case_frame_time() -> None:
    # 8 data bytes, 11-bit id: 135 bits worst case
    assert frame_time_s(8, 1_000_000) == pytest.approx(135e-6)
    assert frame_time_s(0, 500_000) == pytest.approx(55 / 500_000)


def test_jitter_adds_to_the_response_and_blocking_counts() -> None:
    base = [WcrtMessage("hi", 1, 8, 1e-3), WcrtMessage("lo", 2, 8, 1e-3)]
    r0 = analyse(base, 1_000_000)["messages"]
    assert r0["hi"]["blocking_s"] == pytest.approx(135e-6)
    assert r0["hi"]["wcrt_s"] == pytest.approx(2 * 135e-6)
    jittered = analyse([base[0], WcrtMessage("lo", 2, 8, 1e-3, jitter_s=50e-6)], 1_000_000)
    assert jittered["messages"]["lo"]["wcrt_s"] == pytest.approx(r0["lo"]["wcrt_s"] + 50e-6)
