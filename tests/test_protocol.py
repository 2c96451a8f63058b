"""The DBC as wire contract: loads strictly, compiled codecs agree with cantools, E2E works."""

from __future__ import annotations

import pytest
from e2e.crc import calculate_crc8
from hypothesis import given, settings
from hypothesis import strategies as st

from drive_hil.errors import SignalRangeError
from drive_hil.wire.e2e import COUNTER_MODULO, E2EReceiver, E2EStatus, crc_ok
from drive_hil.wire.protocol import MAX_AXES, Protocol, cycle_time_s, load_database, seq_delta

DB = load_database()
PROTOS = [Protocol(axis) for axis in range(MAX_AXES)]
PLAIN = [m for m in DB.messages if not m.is_multiplexed()]


def cantools_message(codec):  # type: ignore[no-untyped-def]
    """cantools' own view of a codec's message: the independent codec to agree with."""
    return DB.get_message_by_name(codec.name)


def test_dbc_loads_strict_and_has_the_contract_messages() -> None:
    names = {m.name for m in DB.messages}
    assert {"EncoderSample", "PhaseCurrents", "VoltageCommand", "EmulatorStatus"} <= names
    for m in DB.messages:
        assert m.length == 8
        assert not m.is_extended_frame
        assert m.frame_id & 0x7 == 0, "DBC lists axis 0; the node id lives in the low bits"
        assert {"E2E_CRC", "E2E_Counter"} <= {s.name for s in m.signals}
        send_type = m.dbc.attributes["GenMsgSendType"].value if "GenMsgSendType" in \
            m.dbc.attributes else 0
        if send_type == 0:  # cyclic
            period = cycle_time_s(m)
            assert period is not None, f"{m.name} lacks a cycle time"
            us = round(period * 1e6)
            # whole milliseconds in the standard attribute, else 0 there (never a wrong 1 ms)
            assert (m.cycle_time or 0) == (us // 1000 if us % 1000 == 0 else 0), m.name


def test_commands_outrank_sensor_frames_on_every_axis() -> None:
    worst_command = max(p.command.frame_id for p in PROTOS)
    best_sensor = min(min(p.encoder.frame_id, p.currents.frame_id) for p in PROTOS)
    assert worst_command < best_sensor
    ids = [c.frame_id for p in PROTOS for c in p.codecs.values()]
    assert len(ids) == len(set(ids)), "IDs must be unique across 8 axes"


def test_sub_millisecond_cycle_attribute() -> None:
    enc = DB.get_message_by_name("EncoderSample")
    assert cycle_time_s(enc) == pytest.approx(1e-4)
    assert cycle_time_s(DB.get_message_by_name("EmulatorStatus")) == pytest.approx(0.01)


def test_crc8_is_sae_j1850() -> None:
    # SAE J1850 CRC-8 check value of "123456789" (AUTOSAR CRC library spec)
    assert calculate_crc8(b"123456789") == 0x4B


def _boundary_values(codec, pick):  # type: ignore[no-untyped-def]
    return [pick(codec.limits[n]) for n in codec.payload_signals]


@pytest.mark.parametrize("name", [m.name for m in PLAIN])
@pytest.mark.parametrize("pick", [lambda lim: lim[0], lambda lim: lim[1],
                                  lambda lim: min(max(0.0, lim[0]), lim[1])],
                         ids=["min", "max", "zero"])
def test_round_trip_at_boundaries(name: str, pick) -> None:  # type: ignore[no-untyped-def]
    codec = PROTOS[3].codecs[name]
    values = _boundary_values(codec, pick)
    data = codec.pack(14, *values)
    status, decoded = codec.check(data)
    assert status == "ok" and decoded is not None
    assert decoded[codec.counter_index] == 14
    ours = codec.decode_dict(data)
    theirs = cantools_message(codec).decode(bytes(data), decode_choices=False)
    for n, v in zip(codec.payload_signals, values, strict=True):
        sig = cantools_message(codec).get_signal_by_name(n)
        assert ours[n] == pytest.approx(v, abs=sig.scale / 2 + 1e-12)
        assert theirs[n] == pytest.approx(ours[n], abs=1e-9)


@pytest.mark.parametrize("name", [m.name for m in PLAIN])
def test_out_of_range_values_are_refused_on_encode(name: str) -> None:
    codec = PROTOS[0].codecs[name]
    _lo, hi = codec.limits[codec.payload_signals[-1]]
    values = [codec.limits[n][0] for n in codec.payload_signals]
    values[-1] = hi + 1.0
    with pytest.raises(SignalRangeError):
        codec.pack(0, *values)
    values[-1] = float("nan")
    with pytest.raises(SignalRangeError):
        codec.pack(0, *values)


@settings(max_examples=300)
@given(payload=st.binary(min_size=8, max_size=8), msg_index=st.integers(0, len(PLAIN) - 1))
def test_compiled_decoder_equals_cantools(payload: bytes, msg_index: int) -> None:
    codec = PROTOS[1].by_id[PLAIN[msg_index].frame_id | 1]
    ours = codec.decode_dict(payload)
    theirs = cantools_message(codec).decode(payload, decode_choices=False, scaling=True)
    for n in codec.signal_names:
        assert ours[n] == pytest.approx(theirs[n], abs=1e-9), n


@settings(max_examples=200)
@given(data=st.data(), msg_index=st.integers(0, len(PLAIN) - 1))
def test_compiled_encoder_equals_cantools(data, msg_index: int) -> None:  # type: ignore[no-untyped-def]
    codec = PROTOS[0].by_id[PLAIN[msg_index].frame_id]
    values = {}
    for n in codec.payload_signals:
        sig = cantools_message(codec).get_signal_by_name(n)
        raw_lo, raw_hi = (round((codec.limits[n][0] - sig.offset) / sig.scale),
                          round((codec.limits[n][1] - sig.offset) / sig.scale))
        values[n] = data.draw(st.integers(raw_lo, raw_hi)) * sig.scale + sig.offset
    counter = data.draw(st.integers(0, COUNTER_MODULO - 1))
    ours = codec.pack_dict(counter, values)
    theirs = bytearray(cantools_message(codec).encode(
        {**values, "E2E_Counter": counter, "E2E_CRC": 0}, strict=False))
    assert ours[1:] == theirs[1:]
    assert crc_ok(ours, codec.frame_id)


@settings(max_examples=200)
@given(bit=st.integers(0, 63), msg_index=st.integers(0, len(PLAIN) - 1))
def test_any_single_bit_flip_fails_the_crc(bit: int, msg_index: int) -> None:
    codec = PROTOS[2].by_id[PLAIN[msg_index].frame_id | 2]
    values = [codec.limits[n][0] for n in codec.payload_signals]
    data = codec.pack(5, *values)
    data[bit // 8] ^= 1 << (bit % 8)
    assert codec.check(data)[0] == "wrong_crc"


def test_frame_of_one_axis_fails_crc_under_another_axis_id() -> None:
    """The data id is the CAN ID, so a frame misrouted to another axis is detected."""
    a0, a1 = PROTOS[0].command, PROTOS[1].command
    data = a0.pack(0, 0, 1.0, 2.0, 3.0, 1)
    assert a0.check(data)[0] == "ok"
    assert a1.check(data)[0] == "wrong_crc"


def test_check_accepts_immutable_bytes() -> None:
    c = PROTOS[0].encoder
    data = bytes(c.pack(1, 5, 1.0, 2.0, 0))
    assert c.check(data)[0] == "ok"
    assert PROTOS[0].estimates.check(bytes(PROTOS[0].estimates.pack(
        0, 0, {"R_s_hat": 1.0, "Psi_m_hat": 0.2, "T_L_hat": 0.0})))[0] == "ok"


def test_wrong_length_is_reported() -> None:
    c = PROTOS[0].encoder
    assert c.check(bytes(7))[0] == "wrong_length"
    assert c.check(bytes(9))[0] == "wrong_length"


def test_e2e_receiver_states() -> None:
    r = E2EReceiver(max_delta_counter=3)
    seq = [(0, True), (1, True), (1, True), (3, True), (10, True), (11, True), (11, False),
           (14, True), (0, True)]
    got = [r.check(c, ok) for c, ok in seq]
    # 10 jumps from 3: WRONGSEQUENCE; 11 continues 10: resynchronize (OK); then 14 after 11
    assert got == [E2EStatus.OK, E2EStatus.OK, E2EStatus.REPEATED, E2EStatus.OKSOMELOST,
                   E2EStatus.WRONGSEQUENCE, E2EStatus.OK, E2EStatus.WRONGCRC,
                   E2EStatus.OKSOMELOST, E2EStatus.OK]
    assert r.lost == 1 + 6 + 2  # 2 after 0; 4..9 skipped by the jump; 12, 13
    assert r.check(15, True) is E2EStatus.WRONGCRC  # 15 is not a profile-1 counter


def test_a_stray_counter_is_detected_once() -> None:
    r = E2EReceiver()
    got = [r.check(c, True) for c in (0, 1, 9, 2, 3)]  # 9: a wrong counter in between
    assert got == [E2EStatus.OK, E2EStatus.OK, E2EStatus.WRONGSEQUENCE, E2EStatus.OK,
                   E2EStatus.OK]
    r = E2EReceiver()
    got = [r.check(c, True) for c in (0, 2, 1, 3)]  # 1 and 2 swapped
    assert got == [E2EStatus.OK, E2EStatus.OKSOMELOST, E2EStatus.WRONGSEQUENCE, E2EStatus.OK]


@given(st.integers(0, 4095), st.integers(-2048, 2047))
def test_seq_delta_inverts_modular_addition(a: int, d: int) -> None:
    assert seq_delta((a + d) % 4096, a) == d


def test_multiplexed_estimates_round_trip_and_checks() -> None:
    codec = PROTOS[5].estimates
    values = {"R_s_hat": 1.0649, "Psi_m_hat": 0.20001, "T_L_hat": -32.768}
    data = codec.pack(9, 0, values)
    status, got = codec.check(data)
    assert status == "ok" and got is not None
    assert got["EstimateSet"] == 0 and got["E2E_Counter"] == 9
    for k, v in values.items():
        assert got[k] == pytest.approx(v, abs=1e-5)
    with pytest.raises(SignalRangeError):
        codec.pack(0, 0, {**values, "R_s_hat": -1.0})
    bad = bytearray(data)
    bad[4] ^= 0x01
    assert codec.check(bad)[0] == "wrong_crc"
    assert codec.check(data[:6])[0] == "wrong_length"


def test_the_wire_is_written_by_name_when_a_dbc_moves_its_signals(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A DBC whose EncoderSample has RotorAngle and RotorSpeed swapped (another layout, the
    same signals): a frame packed by name decodes, with that DBC, to the values by name;
    packed in the old order it would put the speed into the angle."""
    import cantools

    from drive_hil.wire.protocol import Protocol, default_dbc_path

    text = default_dbc_path().read_text()
    text = text.replace(" SG_ RotorAngle : 24|16@1+", " SG_ RotorAngle : 40|16@1+", 1)
    text = text.replace(" SG_ RotorSpeed : 40|16@1-", " SG_ RotorSpeed : 24|16@1-", 1)
    dbc = tmp_path / "moved.dbc"
    dbc.write_text(text)
    old, new = Protocol(0), Protocol(0, dbc=dbc)
    assert old.encoder.payload_signals != new.encoder.payload_signals  # the order moved
    signals = dict(SampleSeq=7, RotorAngle=1.5, RotorSpeed=-12.3, EncoderStatus=0)
    decoded = cantools.database.load_file(str(dbc)).get_message_by_name(
        "EncoderSample").decode(bytes(new.encoder.pack(5, **signals)), decode_choices=False)
    for name, value in signals.items():
        assert decoded[name] == pytest.approx(value, abs=0.01), name
    # in the old order the speed would go into RotorAngle: here its range refuses it
    from drive_hil.errors import SignalRangeError

    with pytest.raises(SignalRangeError, match=r"RotorAngle = -12\.3"):
        new.encoder.pack(5, *[signals[n] for n in old.encoder.payload_signals])


MUX_SETS = sorted(PROTOS[0].estimates.frames)


@settings(max_examples=200)
@given(data=st.data(), mux=st.sampled_from(MUX_SETS), axis=st.integers(0, MAX_AXES - 1))
def test_multiplexed_codec_equals_cantools_both_ways(data, mux: int, axis: int) -> None:  # type: ignore[no-untyped-def]
    codec = PROTOS[axis].estimates
    msg = cantools_message(codec)
    values = {}
    for lay in codec.frames[mux]:
        if lay.name in ("E2E_CRC", "E2E_Counter", codec.mux_name):
            continue
        raw_lo, raw_hi = (round((lay.minimum - lay.offset) / lay.scale),
                          round((lay.maximum - lay.offset) / lay.scale))
        v = data.draw(st.integers(raw_lo, raw_hi)) * lay.scale + lay.offset
        values[lay.name] = min(max(v, lay.minimum), lay.maximum)  # 65535 * 1e-5 > 0.65535
    counter = data.draw(st.integers(0, COUNTER_MODULO - 1))
    ours = codec.pack(counter, mux, values)
    theirs = bytearray(msg.encode({**values, "E2E_Counter": counter, "E2E_CRC": 0,
                                   codec.mux_name: mux}, strict=True))
    assert ours[1:] == theirs[1:]
    status, decoded = codec.check(ours)
    assert status == "ok" and decoded is not None
    assert decoded == pytest.approx(msg.decode(bytes(ours), decode_choices=False), abs=1e-12)
    assert list(decoded) == list(msg.decode(bytes(ours), decode_choices=False))


def test_a_multiplexed_frame_needs_exactly_its_signals_and_a_known_set() -> None:
    codec = PROTOS[0].estimates
    with pytest.raises(KeyError):
        codec.pack(0, 0, {"R_s_hat": 1.0, "Psi_m_hat": 0.2})
    with pytest.raises(KeyError):
        codec.pack(0, 0, {"R_s_hat": 1.0, "Psi_m_hat": 0.2, "T_L_hat": 0.0, "J_hat": 0.1})
    with pytest.raises(SignalRangeError):
        codec.pack(0, 15, {})
    data = bytearray(codec.pack(0, 0, {"R_s_hat": 1.0, "Psi_m_hat": 0.2, "T_L_hat": 0.0}))
    data[1] = (data[1] & 0x0F) | 0xF0  # EstimateSet 15: no such set in the DBC
    from drive_hil.wire.e2e import protect
    protect(data, codec.frame_id)
    assert codec.check(bytes(data)) == ("out_of_range", None)
