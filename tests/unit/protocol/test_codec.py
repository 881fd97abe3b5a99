"""The wire format: golden bytes for every frame of the DBC, round trips, rejections."""

import math

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.support import ROOT
from tvc.protocol.codec import (
    Action,
    Codec,
    CodecError,
    Control,
    ErrorFlag,
    FaultMode,
    Feedback,
    FeedbackFlag,
    FirmwareState,
    GroupTarget,
    Heartbeat,
    ParamAnswer,
    ParamId,
    ParamRead,
    ParamStatus,
    ParamWrite,
    SimFault,
    SimLoad,
    SimLoadQuantity,
    Target,
)
from tvc.protocol.document import render

codec = Codec.from_file()

GOLDEN = [
    (GroupTarget((322.49, 312.3, 330.0), 5), 0x003, "baebc43e4c100955"),
    (Control(0, Action.ESTOP), 0x002, "04000000"),
    (Control(2, Action.SET_WATCHDOG, 250), 0x042, "06fa0000"),
    (Target(3, 331.556, 9), 0x063, "240f0509"),
    (Feedback(1, 322.49, -1.5, 98.4, FirmwareState.ENABLED, FeedbackFlag(0), 7), 0x024, "baeba4f68f3d2070"),
    (Heartbeat(2, FirmwareState.FAULT, ErrorFlag.JAM | ErrorFlag.WATCHDOG, 3, 123456), 0x041, "1401010340e20100"),
    (ParamRead(1, ParamId.KD), 0x025, "03"),
    (ParamWrite(2, ParamId.KP, 60000.0), 0x046, "0100606a47"),
    (ParamAnswer(3, ParamId.FORCE_LIMIT_N, ParamStatus.OUT_OF_RANGE, 1500.0), 0x067, "04020080bb44"),
    (SimFault(1, FaultMode.SENSOR_DRIFT, 0.5), 0x03F, "030000003f"),
    (SimFault(2, FaultMode.COULOMB_FRICTION, 30.0), 0x05F, "0a0000f041"),
    (SimLoad(SimLoadQuantity.THRUST, 100.0), 0x01E, "010000c842"),
    (SimLoad(SimLoadQuantity.LATERAL_J, -20.0), 0x01E, "030000a0c1"),
]


@pytest.mark.parametrize("msg,arbitration_id,hexdata", GOLDEN)
def test_golden_bytes(msg, arbitration_id, hexdata):
    assert codec.encode(msg) == (arbitration_id, bytes.fromhex(hexdata))
    assert codec.decode(arbitration_id, bytes.fromhex(hexdata)) == msg


def test_every_dbc_message_has_a_golden_frame():
    kinds = {m.name.rsplit("_", 1)[0] if m.name[-2] == "_" else m.name for m in codec.db.messages}
    golden_kinds = {
        codec.db.get_message_by_frame_id(aid).name.rsplit("_", 1)[0]
        if codec.db.get_message_by_frame_id(aid).name[-2] == "_"
        else codec.db.get_message_by_frame_id(aid).name
        for _, aid, _ in GOLDEN
    }
    assert kinds == golden_kinds


def test_group_target_layout_by_bit_arithmetic():
    """Independent of cantools: 20-bit µm fields at bits 0, 20, 40 and the counter at 60."""
    value = 322490 | 312300 << 20 | 330000 << 40 | 5 << 60
    assert codec.encode(GroupTarget((322.49, 312.3, 330.0), 5))[1] == value.to_bytes(8, "little")


def test_feedback_layout_by_bit_arithmetic():
    length, vel, force = 322490, (-150) & 0xFFFF, 984
    value = length | vel << 20 | force << 36 | 2 << 52 | 0b0101 << 56 | 7 << 60
    fb = Feedback(1, 322.49, -1.5, 98.4, FirmwareState.ENABLED, FeedbackFlag.ERROR | FeedbackFlag.AT_LIMIT, 7)
    assert codec.encode(fb)[1] == value.to_bytes(8, "little")


lengths = st.integers(min_value=0, max_value=1_048_575).map(lambda um: um / 1000)
node = st.integers(min_value=1, max_value=63)


@given(st.tuples(lengths, lengths, lengths), st.integers(0, 15))
def test_group_target_round_trip(legs, counter):
    out = codec.decode(*codec.encode(GroupTarget(legs, counter)))
    assert out.counter == counter
    assert out.lengths_mm == pytest.approx(legs, abs=1e-9)


@given(
    node,
    lengths,
    st.integers(-32768, 32767),
    st.integers(-32768, 32767),
    st.sampled_from(list(FirmwareState)),
    st.integers(0, 15),
    st.integers(0, 15),
)
def test_feedback_round_trip_any_node(n, length, vel, force, state, flags, counter):
    fb = Feedback(n, length, vel / 100, force / 10, state, FeedbackFlag(flags), counter)
    aid, data = codec.encode(fb)
    assert aid == n << 5 | 0x04
    out = codec.decode(aid, data)
    assert (out.node, out.state, out.flags, out.counter) == (n, state, FeedbackFlag(flags), counter)
    assert (out.length_mm, out.velocity_mms, out.force_n) == pytest.approx((length, vel / 100, force / 10), abs=1e-9)


@given(node, st.sampled_from(list(FirmwareState)), st.integers(0, 0xFFFF), st.integers(0, 255), st.integers(0, 2**32 - 1))
def test_heartbeat_round_trip(n, state, flags, rejected, uptime):
    hb = Heartbeat(n, state, ErrorFlag(flags), rejected, uptime)
    assert codec.decode(*codec.encode(hb)) == hb


@given(node, st.integers(0, 16_777_215).map(lambda um: um / 1000), st.integers(0, 15))
def test_target_round_trip(n, length, counter):
    out = codec.decode(*codec.encode(Target(n, length, counter)))
    assert (out.node, out.counter) == (n, counter) and out.length_mm == pytest.approx(length, abs=1e-9)


@given(st.one_of(node, st.just(0)), st.sampled_from(list(Action)), st.integers(0, 65535))
def test_control_round_trip_per_node_and_for_the_group(n, action, argument):
    assert codec.decode(*codec.encode(Control(n, action, argument))) == Control(n, action, argument)


@given(node, st.sampled_from(list(ParamId)))
def test_param_read_round_trip(n, pid):
    assert codec.decode(*codec.encode(ParamRead(n, pid))) == ParamRead(n, pid)


@given(node, st.sampled_from(list(FaultMode)), st.floats(width=32, allow_nan=False, allow_infinity=False))
def test_sim_fault_round_trip(n, mode, value):
    assert codec.decode(*codec.encode(SimFault(n, mode, value))) == SimFault(n, mode, value)


@given(st.sampled_from(list(SimLoadQuantity)), st.floats(width=32, allow_nan=False, allow_infinity=False))
def test_sim_load_round_trip(quantity, value):
    assert codec.decode(*codec.encode(SimLoad(quantity, value))) == SimLoad(quantity, value)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, 1e39])
def test_a_sim_load_that_is_not_a_finite_float32_does_not_encode(value):
    with pytest.raises(CodecError) as info:
        codec.encode(SimLoad(SimLoadQuantity.THRUST, value))
    assert info.value.reason == "bad_value"


@given(node, st.sampled_from(list(ParamId)), st.floats(width=32, allow_nan=False, allow_infinity=False))
def test_param_round_trip(n, pid, value):
    assert codec.decode(*codec.encode(ParamWrite(n, pid, value))) == ParamWrite(n, pid, value)
    ans = ParamAnswer(n, pid, ParamStatus.OK, value)
    assert codec.decode(*codec.encode(ans)) == ans


@pytest.mark.parametrize(
    "aid,data,reason",
    [
        (0x024, b"\x00" * 7, "bad_length"),
        (0x024, b"\x00" * 9, "bad_length"),
        (0x003, b"\x00" * 4, "bad_length"),
        (0x028, b"\x00" * 8, "unknown_id"),
        (0x000, b"", "unknown_id"),
        (0x7E8, b"\x00" * 8, "unknown_id"),
        (0x022, b"\x63\x00\x00\x00", "bad_value"),  # action 99
        (0x021, bytes([0x0F, 0, 0, 0, 0, 0, 0, 0]), "bad_value"),  # state 15
        (0x01E, bytes.fromhex("010000c8"), "bad_length"),  # SimLoad, 4 bytes
        (0x01E, bytes.fromhex("040000c842"), "bad_value"),  # SimLoad quantity 4
        (0x01E, bytes.fromhex("000000c842"), "bad_value"),  # SimLoad quantity 0
        (0x01E, bytes.fromhex("010000c07f"), "bad_value"),  # SimLoad value NaN
        (0x01E, bytes.fromhex("01000080ff"), "bad_value"),  # SimLoad value -inf
        (0x03E, bytes.fromhex("010000c842"), "unknown_id"),  # SimLoad is group-only: node 1 has no 0x1E
        (0x03F, bytes.fromhex("0c00000000"), "bad_value"),  # SimFault mode 12
    ],
)
def test_malformed_frames_are_rejected_with_a_reason(aid, data, reason):
    with pytest.raises(CodecError) as info:
        codec.decode(aid, data)
    assert info.value.reason == reason


def test_extended_ids_are_rejected():
    with pytest.raises(CodecError) as info:
        codec.decode(0x024, b"\x00" * 8, is_extended_id=True)
    assert info.value.reason == "extended_id"


@pytest.mark.parametrize(
    "msg",
    [
        GroupTarget((1100.0, 300.0, 300.0), 0),
        Target(1, -1.0, 0),
        Feedback(1, 300.0, 400.0, 0.0, FirmwareState.IDLE, FeedbackFlag(0), 0),
        Target(1, math.nan, 0),
    ],
)
def test_values_outside_the_signal_range_do_not_encode(msg):
    with pytest.raises(CodecError):
        codec.encode(msg)


def test_the_codecs_range_check_accepts_and_refuses_what_cantools_strict_does():
    from tvc.protocol.codec import _signal_range

    for m in codec.db.messages:
        mid = {sig.name: 0.5 * sum(_signal_range(sig)) for sig in m.signals}
        for sig in m.signals:
            lo, hi = _signal_range(sig)
            step = abs(sig.conversion.scale)
            m.encode({**mid, sig.name: lo + 0.5 * step}, scaling=True, strict=True)  # inside: fine
            m.encode({**mid, sig.name: hi - 0.5 * step}, scaling=True, strict=True)
            if sig.is_float or sig.conversion.choices:  # a float32 has no next value to refuse at 3.4e38
                continue
            if sig.minimum is not None:
                with pytest.raises(cantools.database.EncodeError, match=sig.name):
                    m.encode({**mid, sig.name: lo - step}, scaling=True, strict=True)
            if sig.maximum is not None:
                with pytest.raises(cantools.database.EncodeError, match=sig.name):
                    m.encode({**mid, sig.name: hi + step}, scaling=True, strict=True)


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_the_codecs_bit_layout_matches_cantools_both_ways(data):
    from tvc.protocol.codec import _signal_range

    m = data.draw(st.sampled_from(sorted(codec._layouts)))
    msg, layout = codec.db.get_message_by_name(m), codec._layouts[m]
    values = {}
    for sig in msg.signals:
        lo, hi = _signal_range(sig)
        if sig.conversion.choices:
            values[sig.name] = int(data.draw(st.sampled_from(sorted(sig.conversion.choices))))
        elif sig.is_float:
            values[sig.name] = data.draw(st.floats(-1e6, 1e6, width=32))
        else:
            values[sig.name] = data.draw(st.floats(max(lo, -1e9), min(hi, 1e9)))
    wire = layout.pack(values)
    assert wire == bytes(msg.encode(values, scaling=True, strict=True))
    assert layout.unpack(wire) == msg.decode(wire, decode_choices=False, scaling=True)


def test_codec_enums_match_the_dbc_value_tables():
    pairs = [
        ("Heartbeat_1", "State", FirmwareState),
        ("Control_1", "Action", Action),
        ("ParamRead_1", "ParamId", ParamId),
        ("ParamAnswer_1", "Status", ParamStatus),
        ("SimFault_1", "Mode", FaultMode),
        ("SimLoad", "Quantity", SimLoadQuantity),
    ]
    for message, signal, enum in pairs:
        choices = codec.db.get_message_by_name(message).get_signal_by_name(signal).choices
        assert {int(k): str(v) for k, v in choices.items()} == {e.value: e.name for e in enum}


def test_protocol_document_matches_the_dbc():
    doc = ROOT / "docs" / "protocol.md"
    assert doc.read_text() == render(), "run `tvc protocol-doc --out docs/protocol.md`"


def test_the_protocol_document_states_the_firmware_defaults_of_the_configuration():
    from tvc.config import load_config

    cfg = load_config(overrides={"sim": {"boot_time_s": 0.5, "watchdog_timeout_ms": 350, "feedback_rate_hz": 250.0}})
    text = render(cfg=cfg)
    assert "after the boot time (0.5 s)" in text and "(default 350 ms," in text and "(default 250 Hz)" in text
    assert "after the boot time (0.2 s)" in render() and "(default 200 ms," in render()
