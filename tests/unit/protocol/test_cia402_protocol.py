"""The CiA 402 protocol module, the shipped EDS (read by python canopen and by a plain INI reader), and the
``[actuators.cia402]`` configuration's checks."""

from __future__ import annotations

import configparser

import canopen
import pytest

from tvc.config import data_path, load_config
from tvc.errors import ConfigError
from tvc.protocol import cia402 as co

pytestmark = pytest.mark.parallel
EDS = data_path("tvc_drive.eds")
# the objects the boot writes or reads and the PDOs map: (index, sub) → (data type, access)
NEEDED = {
    (0x1000, 0): (0x0007, "ro"),
    (0x1017, 0): (0x0006, "rw"),
    (0x1018, 1): (0x0007, "ro"),
    (0x1018, 2): (0x0007, "ro"),
    (0x1400, 1): (0x0007, "rw"),
    (0x1400, 2): (0x0005, "rw"),
    (0x1600, 0): (0x0005, "rw"),
    (0x1800, 1): (0x0007, "rw"),
    (0x1A00, 2): (0x0007, "rw"),
    (0x6040, 0): (0x0006, "rww"),
    (0x6041, 0): (0x0006, "ro"),
    (0x605A, 0): (0x0003, "rw"),
    (0x6060, 0): (0x0002, "rw"),
    (0x6064, 0): (0x0004, "ro"),
    (0x6065, 0): (0x0007, "rw"),
    (0x6077, 0): (0x0003, "ro"),
    (0x607A, 0): (0x0004, "rww"),
    (0x607D, 1): (0x0004, "rw"),
    (0x607D, 2): (0x0004, "rw"),
    (0x6502, 0): (0x0007, "ro"),
}


def test_the_eds_loads_in_python_canopen_with_the_objects_the_boot_needs():
    od = canopen.import_od(str(EDS), 2)
    cfg = load_config().actuators.cia402
    assert od[0x1018][1].default == cfg.vendor_id and od[0x1018][2].default == cfg.product_code
    assert od[0x1000].default & 0xFFFF == 402 and od[0x6502].default & (1 << 7) and od[0x6502].default & 1
    assert od[0x1400][1].default == 0x202 and od[0x1800][1].default == 0x182  # $NODEID resolved
    for index, sub in NEEDED:
        obj = od[index] if sub == 0 and not hasattr(od[index], "subindices") else od[index][sub]
        assert obj.data_type == NEEDED[(index, sub)][0], (hex(index), sub)
    for index, _, _ in co.RPDO1_MAP + co.TPDO1_MAP:
        assert od[index].pdo_mappable


def test_the_eds_reads_as_a_plain_ini_file_and_every_listed_object_is_described():
    """A second reader: configparser, as CiA 306 describes the file (sections, keys), not canopen's parser."""
    ini = configparser.ConfigParser()
    ini.optionxform = str  # type: ignore[assignment,method-assign]
    assert ini.read(EDS, encoding="ascii") == [str(EDS)]
    assert ini["FileInfo"]["EDSVersion"] == "4.0"
    listed = []
    for section in ("MandatoryObjects", "OptionalObjects", "ManufacturerObjects"):
        s = ini[section]
        n = int(s["SupportedObjects"])
        listed += [int(s[str(k)], 16) for k in range(1, n + 1)]
    assert {0x1000, 0x1001, 0x1018} <= set(listed) and len(listed) == len(set(listed))
    for index in listed:
        obj = ini[f"{index:04X}"]
        kind = int(obj["ObjectType"], 16)
        if kind == 0x7:
            assert obj["AccessType"] in ("ro", "rw", "rww", "rwr", "const") and "DataType" in obj
            continue
        assert kind in (0x8, 0x9)
        for sub in range(int(obj["SubNumber"])):
            assert ini.has_section(f"{index:04X}sub{sub}"), f"{index:04X}sub{sub}"
    for (index, sub), (data_type, access) in NEEDED.items():
        name = f"{index:04X}" if ini[f"{index:04X}"]["ObjectType"] == "0x7" else f"{index:04X}sub{sub}"
        assert int(ini[name]["DataType"], 16) == data_type and ini[name]["AccessType"] == access, name


def test_the_power_states_and_the_walk_to_enabled():
    assert co.state_of(0x0250) == co.State.SWITCH_ON_DISABLED
    assert co.state_of(0x0231) == co.State.READY and co.state_of(0x0233) == co.State.SWITCHED_ON
    assert co.state_of(0x1637) == co.State.OPERATION_ENABLED and co.state_of(0x0217) == co.State.QUICK_STOP_ACTIVE
    assert co.state_of(0x0218) == co.State.FAULT and co.state_of(0x021F) == co.State.FAULT_REACTION
    walk = [co.next_controlword(s, "enabled") for s in (co.State.SWITCH_ON_DISABLED, co.State.READY, co.State.SWITCHED_ON)]
    assert walk == [0x06, 0x07, 0x0F]
    assert co.next_controlword(co.State.FAULT, "enabled") == 0x00  # only a fault reset, sent on its own, leaves it
    assert co.next_controlword(co.State.QUICK_STOP_ACTIVE, "enabled") == 0x00
    assert co.next_controlword(co.State.OPERATION_ENABLED, "quick_stop") == 0x02
    assert co.next_controlword(None, "enabled") == 0x00


def test_positions_scale_offset_and_direction():
    s = co.Scale(1000.0, 300.0, -1, 1500.0)
    assert s.position(310.0) == -10_000 and s.length_mm(-10_000) == 310.0
    assert s.limits(299.0, 341.0) == (-41_000, 1_000)
    assert s.force_n(100) == -150.0 and s.torque(-150.0) == 100
    assert co.rpdo1(2, 0x0F, -5) == (0x202, bytes.fromhex("0f00fbffffff"))
    assert co.decode_tpdo1(co.tpdo1(0x1637, 123456, -7)) == co.Tpdo1(0x1637, 123456, -7)
    assert co.decode_tpdo1(co.tpdo1(0x1637, 1, None)).torque_per_mille is None


@pytest.mark.parametrize(
    ("over", "key", "text"),
    [
        ({"heartbeat_producer_ms": 200}, "actuators.cia402.heartbeat_producer_ms", "at most half of control.heartbeat_timeout_s"),
        ({"direction": [1, 0, 1]}, "actuators.cia402.direction", "three of 1 or -1"),
        ({"mode": "ip"}, "actuators.cia402.mode", "is not one of 'csp', 'pp'"),
        ({"eds": ["a.eds"]}, "actuators.cia402.eds", "must be a list of 3 strings"),
        ({"eds": ["a.eds", "", "c.eds"]}, "actuators.cia402.eds", "must be three file names"),
        ({"tpdo_missing_syncs": 0}, "actuators.cia402.tpdo_missing_syncs", "outside the allowed range [1, 1000]"),
    ],
)
def test_bad_cia402_settings_are_refused_naming_the_key(over, key, text):
    with pytest.raises(ConfigError) as exc:
        load_config(overrides={"actuators": {"protocol": "cia402", "cia402": over}})
    assert exc.value.key == key and text in str(exc.value)


def test_the_configuration_s_sizes_are_the_shipped_eds_s_data_types_and_its_sdo_frames_are_expedited():
    """The re-boot at run time sends ``cia402_objects``' values at their ``size``: the EDS's data types agree, and a
    server's answers decode (acknowledge, expedited upload with and without a size, abort, segmented refused)."""
    from tvc.protocol import cia402_objects as objects

    cfg = load_config(
        overrides={"actuators": {"protocol": "cia402", "cia402": {"mode": "pp"}}, "control": {"actuator_watchdog_ms": 25}}
    )
    od = canopen.import_od(str(EDS), 1)
    plan = objects.configuration(cfg, 0, 1)
    assert len(plan) == 24 and len(objects.IDENTITY) == 6  # with the RPDO's deadline and PP's velocity
    for obj in plan:
        var = od[obj.index] if isinstance(od[obj.index], canopen.objectdictionary.ODVariable) else od[obj.index][obj.sub]
        assert len(var.encode_raw(obj.value)) == obj.size, obj
    low = objects.SdoObject(co.OD_SOFTWARE_LIMIT, 1, -2000)
    assert objects.sdo_request(3, low) == (0x603, bytes([0x23, 0x7D, 0x60, 0x01]) + (-2000).to_bytes(4, "little", signed=True))
    assert objects.sdo_request(3, objects.SdoObject(0x6060, 0, 8, 1)) == (0x603, bytes([0x2F, 0x60, 0x60, 0, 8, 0, 0, 0]))
    assert objects.sdo_request(3, objects.IDENTITY[1]) == (0x603, bytes([0x40, 0x18, 0x10, 1, 0, 0, 0, 0]))
    ack = objects.decode_sdo_answer(bytes([0x60, 0x7D, 0x60, 1, 0, 0, 0, 0]))
    assert (ack.index, ack.sub, ack.kind) == (0x607D, 1, "download")
    assert objects.decode_sdo_answer(bytes([0x4B, 0x17, 0x10, 0, 100, 0, 9, 9])).value == 100  # 2 bytes indicated
    assert objects.decode_sdo_answer(bytes([0x42, 0x00, 0x10, 0, 0x92, 0x01, 0x02, 0])).value == 0x20192  # 4, no size
    abort = objects.decode_sdo_answer(bytes([0x80, 0x7D, 0x60, 2]) + (0x06090030).to_bytes(4, "little"))
    assert abort.kind == "abort" and abort.abort_text == "value range of parameter exceeded"
    assert objects.decode_sdo_answer(bytes([0x41, 0x08, 0x10, 0, 20, 0, 0, 0])).kind == "unsupported"  # segmented
    with pytest.raises(ValueError, match="SDO answer of 7 bytes"):
        objects.decode_sdo_answer(b"\x60" * 7)
