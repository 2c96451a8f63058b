"""Real time blames the right side, checked on a simulated clock (no host timing in it): the
emulator wakes late for some ticks while every command arrives in time; none of them may be
counted against the controller, and the watchdog must not fire."""

from __future__ import annotations

import heapq
from collections.abc import Iterable

from drive_hil import motors
from drive_hil.scenario import load_scenario
from drive_hil.wire.frames import Frame
from drive_hil.wire.protocol import Protocol


class SimClock:
    def __init__(self) -> None:
        self.t = 1_000_000_000

    def now_ns(self) -> int:
        return self.t

    def wall_s(self) -> float:
        return self.t * 1e-9


class ScriptedController:
    """A frame link whose far end answers each sample ``delay_ns`` after its currents frame,
    and whose receive wakes the emulator ``oversleep_ns`` late on every ``every``-th wait that
    times out (a host that schedules the emulator late)."""

    def __init__(self, clock: SimClock, period_ns: int, every: int) -> None:
        self.clock, self.proto = clock, Protocol(0)
        self.delay_ns, self.oversleep_ns = period_ns * 3 // 10, period_ns * 12 // 10
        self.every = every
        self.queue: list[tuple[int, int, int, bytes]] = []
        self.n = self.counter = self.seq = self.waits = self.overslept = 0

    def send(self, can_id: int, data: bytes) -> None:
        p = self.proto
        if can_id == p.encoder.frame_id:
            self.seq = int(p.encoder.unpack(data)[p.encoder.index["SampleSeq"]])
        elif can_id == p.currents.frame_id:
            cmd = bytes(p.command.pack(self.counter, self.seq, 1.0, -0.5, -0.5, 1))
            self.counter = (self.counter + 1) % 15
            self.n += 1
            heapq.heappush(self.queue, (self.clock.t + self.delay_ns, self.n,
                                        p.command.frame_id, cmd))

    def recv(self, timeout: float | None) -> Frame | None:
        limit = self.clock.t + round((timeout or 0.0) * 1e9)
        if self.queue and self.queue[0][0] <= limit:
            arrival, _, fid, data = heapq.heappop(self.queue)
            self.clock.t = max(self.clock.t, arrival)
            return arrival * 1e-9, fid, data, 0  # stamped at arrival, as the kernel does
        self.waits += 1
        late = self.oversleep_ns if self.waits % self.every == 0 else 0
        self.overslept += bool(late)
        self.clock.t = max(self.clock.t, limit) + late
        return None

    def set_filters(self, frame_ids: Iterable[int]) -> None:
        return None

    def stats(self) -> dict[str, int]:
        return {}

    def close(self) -> None:
        return None


def test_a_late_emulator_tick_is_not_counted_against_the_controller() -> None:
    # the blame alone: the rig may overrun as often as it likes here (the next test judges it)
    sc = load_scenario("scenarios/pmsm_realtime.toml", ["run.duration_s=0.5",
                                                        "run.watchdog_periods=2",
                                                        "run.max_overrun_rate=1"])
    clock = SimClock()
    period_ns = round(sc.run.control_period_s * 1e9)
    link = ScriptedController(clock, period_ns, every=7)
    res = motors.emulator_node(sc, link, clock=clock).run()  # type: ignore[arg-type]
    s = res.summary()
    assert res.exit_reason == "finished" and res.cycles == sc.cycles
    assert link.overslept > 50 and s["emulator_late_ticks"] > 50  # the emulator was late
    assert s["commands"]["late"] == 0  # every command came before its deadline
    assert s["commands"]["deadline_misses"] == 0 and s["commands"]["lost"] == 0
    assert s["commands"]["emulator_misses"] > 0  # the samples it published late
    assert not res.safe_state["entered"]  # the watchdog saw every command
    # every late wake-up re-phased to wall time and was counted as the rig's
    assert s["overrun"]["events"] == s["emulator_late_ticks"]
    assert s["overrun"]["periods"] >= s["overrun"]["events"]


def test_a_rig_late_on_a_seventh_of_its_ticks_ends_as_its_own_verdict() -> None:
    sc = load_scenario("scenarios/pmsm_realtime.toml", ["run.duration_s=0.5"])
    clock = SimClock()
    link = ScriptedController(clock, round(sc.run.control_period_s * 1e9), every=7)
    res = motors.emulator_node(sc, link, clock=clock).run()  # type: ignore[arg-type]
    s = res.summary()
    assert res.exit_reason == "rig_overrun" and res.cycles == sc.cycles
    assert s["overrun"]["rate"] > sc.run.max_overrun_rate
    assert s["commands"]["deadline_misses"] == 0  # nothing of it is the controller's


def test_a_late_controller_is_still_counted() -> None:
    """The other half: answers that truly come after their deadline are the controller's."""
    sc = load_scenario("scenarios/pmsm_realtime.toml", ["run.duration_s=0.2",
                                                        "run.watchdog_periods=50"])
    clock = SimClock()
    period_ns = round(sc.run.control_period_s * 1e9)
    link = ScriptedController(clock, period_ns, every=10**9)
    link.delay_ns = period_ns * 3 // 2  # every answer 1.5 periods after its sample
    res = motors.emulator_node(sc, link, clock=clock).run()  # type: ignore[arg-type]
    s = res.summary()
    assert s["emulator_late_ticks"] == 0
    assert s["commands"]["late"] > 0.9 * res.cycles


def _late_case(mode: str = "realtime", faults: str | None = None, emulator_misses: int = 0,
               delivered_late: int = 0) -> tuple:  # type: ignore[type-arg]
    sets = [f'run.mode="{mode}"', "run.control_period_s=1e-3"]
    if faults:
        sets.append(f"faults={faults}")
    sc = load_scenario("pmsm_known", sets)
    emu = {"commands": {"late": 1, "emulator_misses": emulator_misses}}
    ctrl = {"timing": {"EncoderSample": {"cycle_s": 1e-3, "late": delivered_late},
                       "EmulatorStatus": {"cycle_s": 0.01, "late": 5}}}
    return sc, emu, ctrl


def test_samples_the_controller_could_not_answer_on_time_name_who_was_late() -> None:
    """report.late_sample_problems: the rig's late samples are the rig's; sensor frames that
    reached the controller late by their kernel stamps are the bus's (the host's), unless the
    scenario injects faults; the status frames' monitors do not count; lockstep has none."""
    from drive_hil.report import late_sample_problems

    assert late_sample_problems(*_late_case()) == []
    assert late_sample_problems(*_late_case("lockstep", emulator_misses=1,
                                            delivered_late=1)) == []
    (rig,) = late_sample_problems(*_late_case(emulator_misses=2))
    assert rig.startswith("rig: 2 sample(s) published late")
    (bus,) = late_sample_problems(*_late_case(delivered_late=3))
    assert bus.startswith("bus: 3 sensor frame(s) reached the controller late")
    drop = '[{kind="drop", target="sensor", start_s=0.1, probability=0.1}]'
    assert late_sample_problems(*_late_case(faults=drop, delivered_late=3)) == []


def test_a_failure_after_late_samples_is_not_judged_against_the_controller(
        monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """report.judged_problems: failed criteria and the controller's lines after samples the
    controller could not answer on time move to not_judged, and the late lines name the side;
    a run that passes gets no such line; without late samples the failure stays the
    controller's, and so is a controller process that died."""
    from drive_hil import report

    for name in ("problems_of", "second_senders", "saturation_problems", "period_problems"):
        monkeypatch.setattr(report, name, lambda *a, **k: [])
    failed = [{"name": "speed_final_error_rpm", "passed": False}]
    ok = [{"name": "speed_final_error_rpm", "passed": True}]
    sc, emu, ctrl = _late_case(emulator_misses=1)
    problems, not_judged = report.judged_problems(sc, emu, ctrl, [], failed, True)
    assert [report.side_of(p) for p in problems] == ["rig"]
    assert report.failed_side(problems) == "rig"
    assert not_judged == ["criterion speed_final_error_rpm"]
    problems, not_judged = report.judged_problems(sc, emu, ctrl, [], ok, True)
    assert (problems, not_judged) == ([], [])
    sc, emu, ctrl = _late_case(delivered_late=1)
    safe = "controller: the emulator ended in its safe state"
    monkeypatch.setattr(report, "problems_of", lambda *a, **k: [safe])
    problems, not_judged = report.judged_problems(sc, emu, ctrl, [], ok, True)
    assert report.failed_side(problems) == "bus"
    assert not_judged == [safe]
    monkeypatch.setattr(report, "problems_of", lambda *a, **k: [])
    died = "controller: controller process was killed by SIGKILL"
    problems, _ = report.judged_problems(sc, emu, ctrl, [died], failed, True)
    assert problems == [died]  # a death is the controller's, late samples or not
    sc, emu, ctrl = _late_case()
    problems, not_judged = report.judged_problems(sc, emu, ctrl, [], failed, True)
    assert (problems, not_judged) == ([], [])
    assert report.failed_side(problems) == "controller"
