"""The CiA 402 backend in virtual time: the boot (``tvc.io.cia402_boot``) against the simulated drives
(``firmware_sim.cia402``), then ``Driver.step`` through ``Cia402Bus``: tracking, the power state machine, e-stop
as quick stop, the faults and their recovery, PP mode. Deterministic: the same figures on every host."""

from __future__ import annotations

import itertools
import unittest.mock

import numpy as np
import pytest

from firmware_sim.cia402 import Cia402Simulator
from tests.support.response import DEMO_STEPS_DEG, FINAL_NEUTRAL_DEG
from tests.support.rig import Rig
from tests.unit.control.test_demo_flight import faults_of, fly_demo, steps_of
from tvc.config import load_config
from tvc.control.cia402_bus import EmcyNote, RebootNote
from tvc.control.status import FaultRaised, ServiceState
from tvc.control.tick import Requests
from tvc.faults import FaultAction, FaultKind
from tvc.io.cia402_boot import BootError
from tvc.protocol import cia402 as co
from tvc.protocol import cia402_objects as objects
from tvc.protocol.codec import FaultMode
from tvc.tools.virtual_time import boot_simulated

pytestmark = pytest.mark.parallel
ANY = unittest.mock.ANY
CIA = {"protocol": "cia402"}


def rig(**overrides) -> Rig:
    overrides.setdefault("actuators", {}).update(CIA)
    return Rig(**overrides)


def rpdos(out) -> dict[int, tuple[int, int]]:
    """The step's RPDO1s by node: (controlword, target)."""
    return {aid - co.RPDO1_BASE: co.decode_rpdo1(d) for aid, d in out.frames if aid & 0x780 == co.RPDO1_BASE}


def faults(r: Rig) -> set[tuple[FaultKind, int | None]]:
    return {(f.kind, f.leg) for f in r.core.faults}


def test_the_boot_writes_the_mapping_the_limits_and_the_heartbeat_and_starts_every_drive():
    r = rig()
    cfg = r.cfg
    c, lim = cfg.actuators.cia402, cfg.limits
    report = r.loop.boot
    assert report is not None and [n.node for n in report.nodes] == [1, 2, 3]
    assert all(n.vendor_id == c.vendor_id and n.product_code == c.product_code and n.attempts == 1 for n in report.nodes)
    assert report.duration_s < 0.5  # boot-up 0.2 s after power-on, then some 40 SDO exchanges each
    for d in r.sim.drives:
        assert d.nmt == co.NmtState.OPERATIONAL
        assert d.get(co.OD_SOFTWARE_LIMIT, 1) == round((lim.stroke_min_mm - c.limit_margin_mm) * 1000)
        assert d.get(co.OD_SOFTWARE_LIMIT, 2) == round((lim.stroke_max_mm + c.limit_margin_mm) * 1000)
        assert d.get(co.OD_MODES) == co.Mode.CYCLIC_SYNC_POSITION
        assert d.get(co.OD_QUICK_STOP_OPTION) == 6 and d.get(0x1017) == 100
        assert d.get(co.OD_FOLLOWING_WINDOW) == 20_000 and d.get(co.OD_FOLLOWING_TIMEOUT) == 200
        assert d._mapping(0x1600) == list(co.RPDO1_MAP) and d._mapping(0x1A00) == list(co.TPDO1_MAP)
        assert d.get(0x1400, 1) == 0x200 + d.node and d.get(0x1800, 1) == 0x180 + d.node
        assert d.get(0x1400, 2) == 1 and d.get(0x1800, 2) == 1


def test_enable_walks_each_drive_through_shutdown_switch_on_and_enable_operation():
    r = rig()
    seen: dict[int, list[int]] = {1: [], 2: [], 3: []}
    r.run(2.0, r.angle(0, 0), until=lambda o: r.state == ServiceState.ACTIVE)
    for out in r.outputs:
        assert out.frames[-1] == co.sync()  # the RPDOs, then the SYNC that applies them
        for node, (cw, _) in rpdos(out).items():
            if not seen[node] or seen[node][-1] != cw:
                seen[node].append(cw)
    assert r.state == ServiceState.ACTIVE
    assert all(s == [0x00, 0x06, 0x07, 0x0F] for s in seen.values()), seen
    assert all(d.state == co.State.OPERATION_ENABLED for d in r.sim.drives)


def test_the_16_s_demo_flies_as_on_the_dbc_firmware(capsys):
    """test_demo_flight's 16 s demo (50 Hz stream, propeller slowing, the rope, the load monitor) on the drives. The
    same plant and motors: the DBC figures, measured the same day: RMS α 0.1040°, β 0.1928°; the rope found at
    14.95 s; thrust 199.9 then 120.0 N; steps' overshoot 0.311 0.155 0.086 0.174 0.224°."""
    f = fly_demo(16.0, control={"load_monitor": True}, actuators=CIA)
    err = np.array(
        [
            [o.status.estimate.alpha_deg - o.status.limited.alpha_deg, o.status.estimate.beta_deg - o.status.limited.beta_deg]
            for o in f.outs
        ]
    )
    rms = np.sqrt(np.mean(err**2, axis=0))
    faults = faults_of(f)
    steps = steps_of(f)
    thrust = [((r.estimate_ns - f.t0_ns) / 1e9, r.thrust_n) for r in f.rig.loads]
    before = np.median([v for t, v in thrust if f.slow_s - 2.0 < t < f.slow_s])
    after = np.median([v for t, v in thrust if f.slow_s + 2.0 < t])
    with capsys.disabled():
        print(
            f"\n[report] CiA 402 demo 16 s: RMS α {rms[0]:.4f}°, β {rms[1]:.4f}°; "
            + ", ".join(f"{t:.2f} s {e.kind.value}" for t, e in faults)
            + f"; thrust {before:.1f} then {after:.1f} N; overshoot "
            + " ".join(f"{s.overshoot_deg:.3f}" for s in steps)
        )
    assert abs(rms[0] - 0.1040) < 0.005 and abs(rms[1] - 0.1928) < 0.005  # 0.1041°, 0.1929°
    assert [(e.kind, e.action) for _, e in faults] == [(FaultKind.DUCT_FOULING, FaultAction.REPORT)]
    assert 0.0 < faults[0][0] - f.rope_s < 1.0
    assert all(o.status.state == ServiceState.ACTIVE for o in f.outs)
    assert [s.final_deg for s in steps] == [pytest.approx(d, abs=1e-6) for d in [*DEMO_STEPS_DEG, FINAL_NEUTRAL_DEG]]
    assert steps[0].overshoot_deg <= 0.4 and all(s.overshoot_deg <= 0.3 for s in steps[1:])  # 0.311, 0.156 ... 0.222
    assert before == pytest.approx(200.0, abs=5.0) and after == pytest.approx(120.0, abs=5.0)


def test_an_estop_sends_quick_stop_to_every_drive_in_the_same_tick_and_a_clear_enables_again():
    r = rig().active()
    r.run(0.3, r.angle(5, 0))
    out = r.tick(r.angle(5, 0), Requests(estop=True))
    assert r.state == ServiceState.ESTOP
    assert {n: cw for n, (cw, _) in rpdos(out).items()} == {1: co.Cw.QUICK_STOP, 2: co.Cw.QUICK_STOP, 3: co.Cw.QUICK_STOP}
    r.tick()  # the SYNC of the e-stop tick applies it at the drive's next physics step (1 ms)
    assert all(d.state == co.State.QUICK_STOP_ACTIVE for d in r.sim.drives)
    assert all(f is not None and f.state.name == "ESTOP" for f in r.bus.feedback)
    held = [d.fw.reading_mm for d in r.sim.drives]
    r.run(0.5, r.angle(5, 0))
    assert all(abs(d.fw.reading_mm - h) < 0.05 for d, h in zip(r.sim.drives, held))  # braked
    r.tick(r.angle(5, 0), Requests(clear=True))
    r.run(2.0, r.angle(5, 0), until=lambda o: r.state == ServiceState.ACTIVE)
    assert r.state == ServiceState.ACTIVE and all(d.state == co.State.OPERATION_ENABLED for d in r.sim.drives)


def test_a_following_error_is_an_emcy_named_and_disables_then_the_fault_reset_recovers_it():
    r = rig().active()
    r.run(0.3, r.angle(5, 0))
    r.sim.inject_following_error(2)
    outs = r.run(0.1, r.angle(5, 0), until=lambda o: r.state == ServiceState.DISABLED)
    assert r.state == ServiceState.DISABLED and len(outs) <= 3  # EMCY and TPDO after the drive's next step
    assert (FaultKind.ACTUATOR_FAULT, 1) in faults(r)
    notes = [n for o in outs for n in o.notes if isinstance(n, EmcyNote)]
    assert [(n.leg, n.emcy.code, n.emcy.name) for n in notes] == [(1, 0x8611, "following error")]
    assert "error register 0x21 (generic, device profile)" in notes[0].emcy.text
    assert r.sim.drive_of[2].statusword() & co.Sw.FOLLOWING_ERROR
    # the fault's action (disable: 0x00 to all) and the retry rule of docs/faults.md (CLEAR_FAULT at once, then
    # every fault_retry_s, fault_retries times): here the fault reset 0x80 to the faulted drive, in the same tick
    assert rpdos(outs[-1]) == {1: (0x00, ANY), 2: (co.Cw.FAULT_RESET, ANY), 3: (0x00, ANY)}
    later = r.run(3.0, r.angle(5, 0), until=lambda o: r.state == ServiceState.ACTIVE)
    assert not [n for o in later for n, (cw, _) in rpdos(o).items() if cw == co.Cw.FAULT_RESET]
    assert r.state == ServiceState.ACTIVE and r.sim.drive_of[2].state == co.State.OPERATION_ENABLED
    assert len(later) / r.cfg.control.rate_hz <= r.cfg.control.enable_timeout_s + 0.05  # ENABLE's repeat: 1 s


def test_a_silent_drive_is_found_by_its_missing_tpdos_within_the_configured_syncs():
    r = rig().active()
    r.sim.inject(3, FaultMode.SILENT)
    n = r.cfg.actuators.cia402.tpdo_missing_syncs
    outs = r.run(1.0, r.angle(0, 0), until=lambda o: (FaultKind.SILENT, 2) in faults(r))
    assert (FaultKind.SILENT, 2) in faults(r)
    assert n <= len(outs) <= n + 2  # the missing TPDOs of n SYNCs (100 ms at 200 Hz); the feedback timeout: 100 ms
    assert any("no TPDO for" in f.detail for f in r.core.faults)
    assert r.state == ServiceState.HOLD


def test_a_lost_heartbeat_is_silent_after_the_consumer_timeout():
    r = rig().active()
    r.sim.drive_of[1].put(0x1017, 0)  # the producer stops; TPDOs go on
    outs = r.run(1.0, r.angle(0, 0), until=lambda o: (FaultKind.SILENT, 0) in faults(r))
    assert (FaultKind.SILENT, 0) in faults(r)
    lost_s = len(outs) / r.cfg.control.rate_hz
    assert 0.25 <= lost_s <= 0.36  # the last heartbeat up to 100 ms before, then heartbeat_timeout_s (0.35 s)


@pytest.mark.parametrize(
    ("mode", "value", "kind", "within_s"),
    [
        (FaultMode.SENSOR_STUCK, 0.0, FaultKind.SENSOR_STUCK, 0.6),
        (FaultMode.SENSOR_SPIKE, 20.0, FaultKind.SENSOR_JUMP, 0.6),
    ],
)
def test_the_motor_and_sensor_faults_are_found_as_on_the_dbc_firmware(mode, value, kind, within_s):
    r = rig().active()
    r.run(0.3, r.angle(0, 0))
    r.sim.inject(2, mode, value)
    outs = r.run(
        3.0, lambda t: r.angle(10 if int(t * 2) % 2 else -10, 0), until=lambda o: any(f.kind == kind for f in r.core.faults)
    )
    assert any(f.kind == kind and f.leg in (1, None) for f in r.core.faults), r.core.faults
    assert len(outs) / r.cfg.control.rate_hz <= within_s


def test_a_jammed_leg_is_held_by_leg_tracking_then_its_drive_faults_with_motor_blocked():
    """As the fault matrix's "actuator 1 jammed" (DBC: leg_tracking first, then the firmware's jam, within 3 s)."""
    r = rig().active()
    r.run(0.5, r.angle(5, 5))
    r.sim.inject(1, FaultMode.JAM)
    outs = r.run(4.0, r.angle(0, 10), until=lambda o: r.state == ServiceState.DISABLED)
    raised = [(k, e.kind) for k, o in enumerate(outs) for e in o.events if isinstance(e, FaultRaised)]
    assert raised[0][1] == FaultKind.LEG_TRACKING and 0.5 <= raised[0][0] / 200 <= 0.8  # 0.65 s
    assert raised[1][1] == FaultKind.ACTUATOR_FAULT and raised[1][0] / 200 <= 3.0  # 2.29 s
    notes = [n.emcy for o in outs for n in o.notes if isinstance(n, EmcyNote)]
    assert [(e.node, e.code, e.name) for e in notes] == [(1, 0x7121, "motor blocked")]
    assert r.state == ServiceState.DISABLED


def sdo_sent(outs, node: int) -> list[tuple[int, int, int | None]]:
    """(index, sub, value or None for a read) of the SDO requests the steps sent to a node."""
    out = []
    for o in outs:
        for aid, data in o.frames:
            if aid == co.SDO_RX_BASE + node:
                index, sub = int.from_bytes(data[1:3], "little"), data[3]
                size = 4 - ((data[0] >> 2) & 3)
                out.append((index, sub, None if data[0] == 0x40 else int.from_bytes(data[4 : 4 + size], "little")))
    return out


def test_a_drive_that_resets_mid_flight_is_rebooted_over_sdo_and_flies_again(capsys):
    """Drive 1 resets (power, watchdog) while flying at (5°, 3°): silent (hold, the other legs hold), its boot-up
    starts the re-boot (the boot's identity reads and writes, one SDO a tick, then NMT start), then IDLE, and the
    core's ENABLE walks it back (its repeat: enable_timeout_s after the last). No leg moves, the pose stays."""
    r = rig().active()
    r.run(0.5, r.angle(5, 3))
    cfg, period_s = r.cfg, 1 / r.cfg.control.rate_hz
    before = [d.fw.reading_mm for d in r.sim.drives]
    r.sim.inject(1, FaultMode.REBOOT)
    outs = r.run(1.0, r.angle(5, 3), until=lambda o: o.status.state != ServiceState.ACTIVE)
    outs += r.run(3.0, r.angle(5, 3), until=lambda o: o.status.state == ServiceState.ACTIVE)
    took_s = len(outs) * period_s
    states = {o.status.state for o in outs}
    raised = [(k * period_s, e.kind, e.leg, e.detail) for k, o in enumerate(outs) for e in o.events if isinstance(e, FaultRaised)]
    notes = [(k * period_s, n) for k, o in enumerate(outs) for n in o.notes if isinstance(n, RebootNote)]
    legs = np.array([[a.length_mm for a in o.status.actuators] for o in outs])
    pose = np.array([[o.status.estimate.alpha_deg, o.status.estimate.beta_deg] for o in outs if o.status.estimate])
    with capsys.disabled():
        print(
            f"\n[report] CiA 402 drive reset mid-flight: active again after {took_s:.3f} s; "
            + ", ".join(f"{t:.3f} s {n.outcome} ({n.elapsed_s:.3f} s)" for t, n in notes)
            + f"; legs moved at most {np.abs(np.diff(legs, axis=0)).max():.3f} mm a tick, "
            f"{np.abs(legs - before).max():.3f} mm in all; the pose off (5°, 3°) by at most "
            f"{np.abs(pose - (5.0, 3.0)).max():.3f}°"
        )
    assert r.state == ServiceState.ACTIVE and states <= {ServiceState.ACTIVE, ServiceState.HOLD, ServiceState.ENABLING}
    assert all(k != FaultKind.ACTUATOR_FAULT for _, k, _, _ in raised), raised
    assert (FaultKind.SILENT, 0) in {(k, leg) for _, k, leg, _ in raised}
    assert [n.outcome for _, n in notes] == ["started", "done"] and notes[0][1].node == 1
    # the same objects as the boot, in its order, each once: the identity read, the configuration written
    plan = objects.IDENTITY + objects.configuration(cfg, 0, 1)
    assert sdo_sent(outs, 1) == [(o.index, o.sub, o.value) for o in plan] and not sdo_sent(outs, 2) + sdo_sent(outs, 3)
    assert [f for o in outs for f in o.frames if f[0] == co.NMT_ID] == [co.nmt(co.Nmt.START, 1)]
    d = r.sim.drive_of[1]
    assert d.nmt == co.NmtState.OPERATIONAL and d.state == co.State.OPERATION_ENABLED
    assert d.get(co.OD_SOFTWARE_LIMIT, 2) == round((cfg.limits.stroke_max_mm + cfg.actuators.cia402.limit_margin_mm) * 1000)
    assert d._mapping(0x1600) == list(co.RPDO1_MAP) and d._mapping(0x1A00) == list(co.TPDO1_MAP) and d.get(0x1017) == 100
    # one SDO exchange a tick: the boot-up 0.2 s after the reset (sim.boot_time_s), then len(plan) + 1 ticks
    assert notes[1][1].elapsed_s == pytest.approx((len(plan) + 1) * period_s, abs=1.5 * period_s)
    # the core's recovery: ENABLE again enable_timeout_s after the last one at the latest, then three ticks
    assert took_s <= cfg.sim.boot_time_s + notes[1][1].elapsed_s + cfg.control.enable_timeout_s + 5 * period_s
    # no jump: drive 1 is enabled at its own position (its first enable-operation RPDO's target), no leg moves
    started = round(notes[0][0] / period_s)
    k = next(k for k in range(started, len(outs)) if rpdos(outs[k])[1][0] == co.Cw.ENABLE_OPERATION)
    assert rpdos(outs[k])[1][1] == r.bus.drives[0].scale.position(legs[k, 0])
    assert np.abs(np.diff(legs, axis=0)).max() < 0.05 and np.abs(legs - before).max() < 1.0
    assert np.abs(pose - (5.0, 3.0)).max() < 0.3


@pytest.mark.parametrize(
    ("node", "spoil", "what", "detail"),
    [
        (2, "refuse", "0x607D:02", "write of 341000 refused, SDO abort 0x06090030 (value range of parameter exceeded)"),
        (1, "identity", "0x1018:01", "vendor id 0x0000ABCD, configured 0x00000C1A"),
        (3, "mute", "0x1000:00", "no SDO answer within 0.3 s, 4 attempts"),
    ],
)
def test_a_drive_whose_reboot_is_refused_stays_an_actuator_fault_naming_the_node_and_the_object(node, spoil, what, detail):
    r = rig().active()
    r.run(0.2, r.angle(0, 0))
    d = r.sim.drive_of[node]
    if spoil == "refuse":
        d.faults.refuse[(co.OD_SOFTWARE_LIMIT, 2)] = 0x06090030
    r.sim.inject(node, FaultMode.REBOOT)
    if spoil == "identity":
        d.put(0x1018, 0x0000ABCD, 1)  # after its power-on: another drive in its place
    if spoil == "mute":
        d.sdo_request = lambda data: None  # heartbeats and boot-up, no SDO answers
    outs = r.run(3.0, r.angle(0, 0), until=lambda o: (FaultKind.ACTUATOR_FAULT, node - 1) in faults(r))
    fault = next(f for f in r.core.faults if f.kind == FaultKind.ACTUATOR_FAULT)
    assert fault.leg == node - 1 and fault.detail == f"re-boot after a reset failed: node {node}, {what}: {detail}"
    notes = [n for o in outs for n in o.notes if isinstance(n, RebootNote)]
    assert [n.outcome for n in notes] == ["started", "failed"] and notes[1].detail.endswith(f"{what}: {detail}")
    later = r.run(0.5, r.angle(0, 0))  # it stays (the core's fault reset, sent at once, does not re-boot it)
    assert r.state == ServiceState.DISABLED and (FaultKind.ACTUATOR_FAULT, node - 1) in faults(r)
    assert not [f for o in outs + later for f in o.frames if f[0] == co.NMT_ID] and d.nmt != co.NmtState.OPERATIONAL


def test_a_drive_that_keeps_resetting_while_it_is_rebooted_fails_after_the_retries():
    r = rig(actuators={"cia402": {"boot_retries": 1}}).active()
    seen: list[RebootNote] = []
    for _ in range(3):  # reset, and again each time its boot-up has started a re-boot
        r.sim.inject(1, FaultMode.REBOOT)
        outs = r.run(1.0, r.angle(0, 0), until=lambda o: any(isinstance(n, RebootNote) for n in o.notes))
        seen += [n for n in outs[-1].notes if isinstance(n, RebootNote)]
    assert [(n.outcome, n.detail) for n in seen] == [
        ("started", "boot-up 1"),
        ("started", "boot-up 2"),
        ("failed", "node 1, boot-up: reset again 2 times while it was re-booted"),
    ]
    r.run(0.05, r.angle(0, 0))
    assert (FaultKind.ACTUATOR_FAULT, 0) in faults(r) and r.state == ServiceState.DISABLED


def test_profile_position_mode_acknowledges_each_set_point_and_tracks_a_step():
    r = rig(actuators={"cia402": {"mode": "pp"}}).active()
    assert all(d.get(co.OD_MODES) == co.Mode.PROFILE_POSITION for d in r.sim.drives)
    outs = r.run(1.5, r.angle(8, 0))
    bits = [rpdos(o)[1][0] & co.CW_NEW_SET_POINT for o in outs]
    rises = sum(1 for a, b in itertools.pairwise(bits) if b and not a)
    assert rises >= 20  # new set-points all along, each held until acknowledged (bit 12), then bit 4 cleared
    e = outs[-1].status.estimate
    assert e is not None and abs(e.alpha_deg - 8.0) < 0.3 and abs(e.beta_deg) < 0.3


def _sim(**overrides) -> tuple[Cia402Simulator, object]:
    overrides.setdefault("actuators", {}).update(CIA)
    cfg = load_config(overrides=overrides)
    return Cia402Simulator(cfg), cfg


def test_a_drive_that_refuses_an_sdo_stops_the_boot_naming_the_node_the_object_and_the_abort_code():
    sim, cfg = _sim()
    sim.drive_of[2].faults.refuse[(co.OD_SOFTWARE_LIMIT, 2)] = 0x06090030
    with pytest.raises(BootError) as exc:
        boot_simulated(cfg, sim)
    assert exc.value.node == 2 and exc.value.what == "0x607D:02"
    assert "refused, SDO abort 0x06090030" in str(exc.value) and "CiA 402 node 2" in str(exc.value)


def test_a_drive_that_boots_late_is_reset_again_and_booted_within_the_retries():
    sim, cfg = _sim()
    sim.delay_boot(3, 1.5)  # boot_timeout_s 1 s: the first attempt misses it
    report = boot_simulated(cfg, sim)
    assert [n.attempts for n in report.nodes] == [1, 1, 2]
    assert 1.5 <= report.nodes[2].boot_up_s <= 1.55 and report.nodes[0].boot_up_s <= 0.25


def test_a_drive_that_never_boots_is_a_boot_error_after_every_retry():
    sim, cfg = _sim(actuators={"cia402": {"boot_retries": 1, "boot_timeout_s": 0.5}})
    sim.inject(1, FaultMode.SILENT)
    with pytest.raises(BootError) as exc:
        boot_simulated(cfg, sim)
    assert exc.value.node == 1 and exc.value.what == "boot-up" and "2 attempts" in str(exc.value)
    assert sim.now_ns >= 1.0e9  # both attempts waited their timeout


def test_a_drive_with_another_identity_is_refused():
    sim, cfg = _sim()
    sim.drive_of[1].put(0x1018, 0x0000ABCD, 1)
    with pytest.raises(BootError) as exc:
        boot_simulated(cfg, sim)
    assert exc.value.node == 1 and exc.value.what == "0x1018:01"
    assert "vendor id 0x0000ABCD, configured 0x00000C1A" in str(exc.value)


def test_emcy_codes_and_registers_are_named():
    e = co.decode_emcy(2, co.emcy(2, 0x8611, 0x21)[1])
    assert e.text == "EMCY 0x8611 following error, error register 0x21 (generic, device profile)"
    assert co.emcy_name(0x2311) == "current (0x2311)" and co.emcy_name(0xFF42) == "device specific"
    assert co.emcy_name(0x8130) == "life guard or heartbeat error"
    with pytest.raises(ValueError, match="EMCY of 7 bytes"):
        co.decode_emcy(2, b"\0" * 7)


def test_the_rpdo_deadline_holds_a_drive_whose_targets_stop_and_the_next_target_resumes_it():
    """control.actuator_watchdog_ms is written as RPDO1's event timer (0x1400:05, CiA 301's deadline): missing
    targets that long, the drive holds where it is and says so (EMCY 0x8250); the next RPDO resumes it."""
    r = rig(control={"actuator_watchdog_ms": 25}).active()
    assert all(d.get(0x1400, 5) == 25 for d in r.sim.drives)
    r.run(0.3, r.angle(5, 0))
    r.drop_tx = True  # the driver's frames stop reaching the drives: no RPDO, no SYNC
    outs = r.run(0.04, r.angle(5, 0))
    assert all(d.fw.state.name == "HOLDING" for d in r.sim.drives)
    codes = [(k, n.emcy.code) for k, o in enumerate(outs) for n in o.notes if isinstance(n, EmcyNote)]
    assert [c for _, c in codes] == [0x8250] * 3 and all(5 <= k <= 6 for k, _ in codes)  # 25-30 ms after the last
    r.drop_tx = False
    r.run(0.05, r.angle(5, 0))
    assert all(d.fw.state.name == "ENABLED" for d in r.sim.drives) and r.state == ServiceState.ACTIVE
