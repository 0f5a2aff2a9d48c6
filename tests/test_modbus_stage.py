"""Modbus stage driver against the emulated controller: pymodbus over loopback TCP and RTU on a pty pair."""
from __future__ import annotations

import math
import socket
import threading
import time

import pytest

from axis_helpers import assert_stopped, stop_while_waiting

from acr.daemon.composition import axis_from_table
from acr.drivers.axes.modbus import POLL_SLOW_S
from acr.drivers.errors import (CommunicationError, DeviceFault, DriverConfigError, FirmwareVersionError,
                            LimitError, MotionTimeout)
from acr.twin.plant import AxisPlant
from acr.firmware_protocols.motion_profile import MotionLimits
from acr.firmware_protocols.modbus_stage import registers
from acr.firmware_protocols.modbus_stage.emulator import (ModbusStageConfig, ModbusStageEmulator,
                                                      ModbusStageRtuEmulator)

SPEED_DEG_S = 30.0
ACCEL_DEG_S2 = 120.0
FAULT_DEADLINE_S = 1.0
INDEX_DEG = -5.0


def profile(emu_kind: str, plant: AxisPlant, config: ModbusStageConfig):
    if emu_kind == "tcp":
        emu = ModbusStageEmulator(plant, config=config).start()
        return emu, dict(driver="modbus-tcp", host="127.0.0.1", port=emu.port)
    emu = ModbusStageRtuEmulator(plant, config=config).start()
    return emu, dict(driver="modbus-rtu", serial_port=emu.client_port, baudrate=115200)


def section(base: dict, **overrides: object) -> dict:
    s = dict(base, travel_min_deg=-90, travel_max_deg=90, speed_deg_s=SPEED_DEG_S, accel_deg_s2=ACCEL_DEG_S2,
             timeout_s=0.2, following_error_window_deg=0.5)
    s.update(overrides)
    return s


@pytest.fixture(params=["tcp", "rtu"])
def rig(request):
    plant = AxisPlant("pan", MotionLimits(max_speed=2.0, max_accel=8.0), 0.0)
    emu, base = profile(request.param, plant, ModbusStageConfig(index_position=math.radians(INDEX_DEG)))
    axis = axis_from_table("pan", section(base))
    axis.enable()
    yield emu, axis, plant
    axis.shutdown()
    emu.stop()


@pytest.fixture
def tcp_rig():
    plant = AxisPlant("pan", MotionLimits(max_speed=2.0, max_accel=8.0), 0.0)
    emu, base = profile("tcp", plant, ModbusStageConfig())
    axis = axis_from_table("pan", section(base))
    axis.enable()
    yield emu, axis, plant
    axis.shutdown()
    emu.stop()


def test_home_and_move_in_profile_time(rig):
    emu, axis, plant = rig
    axis.home(3.0)
    assert axis.status().homed
    assert math.degrees(plant.position()) == pytest.approx(INDEX_DEG, abs=1e-9)
    assert axis.position() == pytest.approx(0.0, abs=1e-5)
    t0 = time.monotonic()
    axis.move_to(math.radians(20.0))
    axis.wait_in_position(5.0)
    elapsed = time.monotonic() - t0
    # by hand: 20 deg at 30 deg/s, 120 deg/s^2 reaches cruise (d > v^2/a = 7.5 deg): d/v + v/a s
    expected = 20.0 / 30.0 + 30.0 / 120.0                       # 0.91667 s
    assert (SPEED_DEG_S, ACCEL_DEG_S2) == (30.0, 120.0)
    assert expected - 0.005 <= elapsed < expected + FAULT_DEADLINE_S   # physics below, a deadline above
    assert math.degrees(axis.position()) == pytest.approx(20.0, abs=0.001)
    assert math.degrees(plant.position()) == pytest.approx(15.0, abs=0.001)
    st = axis.status()
    assert st.in_position and st.enabled and not st.fault


def test_limits_refused_before_motion(rig):
    emu, axis, plant = rig
    with pytest.raises(LimitError, match="axis pan"):
        axis.move_to(math.radians(120.0))
    assert plant.target() == 0.0 and not plant.is_moving()


def test_controller_limit_refuses_with_exception_code(tcp_rig):
    emu, axis, plant = tcp_rig
    axis._write(registers.LIMIT_MAX.address, registers.to_words(10_000, True), "narrow the controller limit")   # 10 deg
    with pytest.raises(DeviceFault) as exc:
        axis.move_to(math.radians(20.0))
    assert exc.value.code == 3 and "illegal data value" in str(exc.value)
    assert plant.target() == 0.0



def test_injected_fault_named_and_stopped(rig):
    emu, axis, plant = rig
    axis.move_to(math.radians(60.0))
    time.sleep(0.3)
    t0 = time.monotonic()
    emu.inject_fault(registers.FAULT_OVERTEMPERATURE)
    with pytest.raises(DeviceFault) as exc:
        axis.wait_in_position(5.0)
    assert time.monotonic() - t0 < FAULT_DEADLINE_S
    assert exc.value.code == registers.FAULT_OVERTEMPERATURE and "over-temperature" in str(exc.value)
    assert "axis pan" in str(exc.value) and "device 1" in str(exc.value)
    assert_stopped(plant)
    assert 0.0 < math.degrees(plant.position()) < 60.0
    axis.enable()                                       # clears the fault
    axis.move_to(0.0)
    axis.wait_in_position(5.0)
    assert plant.position() == pytest.approx(0.0, abs=1e-9)


def test_motion_timeout_stops(tcp_rig):
    emu, axis, plant = tcp_rig
    axis.move_to(math.radians(80.0))
    t0 = time.monotonic()
    with pytest.raises(MotionTimeout, match="target 80.000 deg"):
        axis.wait_in_position(0.3)
    assert 0.3 <= time.monotonic() - t0 < 0.3 + FAULT_DEADLINE_S
    assert_stopped(plant)
    assert 0.0 < math.degrees(plant.position()) < 10.0


def test_stop_from_another_thread_ends_the_wait(rig):
    emu, axis, plant = rig
    axis.move_to(math.radians(80.0))
    errors, elapsed = stop_while_waiting(axis)
    assert elapsed < FAULT_DEADLINE_S
    assert len(errors) == 1 and isinstance(errors[0], MotionTimeout) and "stopped" in str(errors[0])
    assert_stopped(plant)
    axis.move_to(0.0)
    axis.wait_in_position(5.0)
    assert plant.position() == pytest.approx(0.0, abs=1e-9)


def test_stall_is_a_following_error(tcp_rig):
    emu, axis, plant = tcp_rig
    axis.move_to(math.radians(60.0))
    time.sleep(0.3)
    t0 = time.monotonic()
    emu.inject_stall()
    with pytest.raises(DeviceFault) as exc:
        axis.wait_in_position(5.0)
    # the 0.5 deg window at 30 deg/s (17 ms), then at most one slow poll period
    assert time.monotonic() - t0 < FAULT_DEADLINE_S
    assert exc.value.code == registers.FAULT_FOLLOWING_ERROR
    assert_stopped(plant)


def test_silent_controller_is_a_communication_error(rig):
    emu, axis, plant = rig
    axis.move_to(math.radians(60.0))
    time.sleep(0.2)
    t0 = time.monotonic()
    emu.inject_silent()
    with pytest.raises(CommunicationError, match="no answer to read status within 0.2 s") as exc:
        axis.wait_in_position(5.0)
    assert time.monotonic() - t0 < FAULT_DEADLINE_S
    assert "axis pan" in str(exc.value) and "Modbus" in str(exc.value)
    assert_stopped(plant)


def test_late_answer_times_out(rig):
    emu, axis, plant = rig
    emu.inject_late()
    t0 = time.monotonic()
    with pytest.raises(CommunicationError, match="read status"):
        axis.position()
    assert 0.19 < time.monotonic() - t0 < 0.2 + FAULT_DEADLINE_S
    emu.clear_injections()
    time.sleep(emu.logic.config.late_delay_s)
    if axis.settings.transport == "rtu":
        # no transaction id in RTU: the late answer must be flushed, never taken for this one
        assert axis.position() == pytest.approx(0.0, abs=1e-6)
        return
    # TCP: the late answer carries an old transaction id and is refused
    for _ in range(2):
        try:
            assert axis.position() == pytest.approx(0.0, abs=1e-6)
            break
        except CommunicationError as exc:
            assert "transaction id" in str(exc)
    else:
        pytest.fail("no valid answer after the late one")


def test_garbage_answers_are_communication_errors(rig):
    emu, axis, plant = rig
    axis.move_to(math.radians(60.0))
    time.sleep(0.2)
    t0 = time.monotonic()
    emu.inject_garbage()
    with pytest.raises(CommunicationError, match="answer to read status"):
        axis.wait_in_position(5.0)
    assert time.monotonic() - t0 < FAULT_DEADLINE_S
    # the stop request got through (requests are not corrupted, only answers)
    assert_stopped(plant)


@pytest.mark.parametrize("version,message", [(registers.encode_version(3, 0), "protocol 3.0"),
                                             (registers.encode_version(2, 0), "protocol 2.0")])
def test_version_mismatch_refused(version, message):
    plant = AxisPlant("pan", MotionLimits(2.0, 8.0))
    emu, base = profile("tcp", plant, ModbusStageConfig(protocol_version=version))
    try:
        axis = axis_from_table("pan", section(base))
        with pytest.raises(FirmwareVersionError, match=message):
            axis.enable()
        axis.shutdown()
    finally:
        emu.stop()


def test_nothing_listening():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    axis = axis_from_table("pan", section(dict(driver="modbus-tcp", host="127.0.0.1", port=port)))
    with pytest.raises(CommunicationError, match="cannot connect"):
        axis.enable()


@pytest.mark.parametrize("overrides,message", [
    (dict(serial_port="/dev/ttyUSB0"), r"^\[pan\] option 'serial_port' = '/dev/ttyUSB0': unknown key"),
    (dict(device_id=0), r"^\[pan\] option 'device_id' = 0: must be >= 1$"),
    (dict(driver="modbus-udp"), r"^\[pan\] option 'driver' = 'modbus-udp': not one of cia402, modbus-tcp, "),
    (dict(transport="tcp"), r"^\[pan\] option 'transport' = 'tcp': is implied by driver = 'modbus-tcp'$"),
    (dict(travel_min_deg=100), r"^\[pan\] option 'travel_min_deg' = 100: must be below travel_max_deg$"),
    (dict(speed_deg_s="fast"), r"^\[pan\] option 'speed_deg_s' = 'fast': expected a number$"),
])
def test_bad_config_names_the_key(overrides, message):
    with pytest.raises(DriverConfigError, match=message):
        axis_from_table("pan", section(dict(driver="modbus-tcp", host="127.0.0.1"), **overrides))


# -- byte transcripts ------------------------------------------------------------------------------
def test_transcript_raw_tcp_frames(tcp_rig):
    """MBAP frames on the wire: version read, a refused command, a status read."""
    emu, axis, plant = tcp_rig
    with socket.create_connection(("127.0.0.1", emu.port), timeout=1.0) as s:
        def exchange(request: str) -> str:
            s.sendall(bytes.fromhex(request))
            return s.recv(256).hex(" ")
        # tid 0x0101, FC 3, address 0, 2 registers -> protocol 2.1 (0x0201), firmware 1.4 (0x0104)
        assert exchange("01 01 00 00 00 06 01 03 00 00 00 02") == "01 01 00 00 00 07 01 03 04 02 01 01 04"
        # FC 16 to COMMAND (12) with the undefined command 9 -> exception 3 (illegal data value)
        assert exchange("01 02 00 00 00 09 01 10 00 0c 00 01 02 00 09") == "01 02 00 00 00 03 01 90 03"
        # writing the read-only status register -> exception 2 (illegal data address)
        assert exchange("01 03 00 00 00 09 01 10 00 02 00 01 02 00 00") == "01 03 00 00 00 03 01 90 02"
        # FC 6 to COMMAND := STOP (5): the normal reply echoes the request
        assert exchange("01 05 00 00 00 06 01 06 00 0c 00 05") == "01 05 00 00 00 06 01 06 00 0c 00 05"
        # status: enabled | in position (0x0005), no fault, actual position 0
        assert exchange("01 04 00 00 00 06 01 03 00 02 00 04") == "01 04 00 00 00 0b 01 03 08 00 05 00 00 00 00 00 00"


def test_transcript_driver_version_check():
    """A scripted server: the driver's exact first request, answered with protocol 1.9."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    port = server.getsockname()[1]
    seen: list[str] = []

    def script() -> None:
        conn, _ = server.accept()
        with conn:
            request = conn.recv(256)
            seen.append(request.hex(" "))
            conn.sendall(request[:2] + bytes.fromhex("00 00 00 07 01 03 04 01 09 01 04"))
            conn.recv(256)
    t = threading.Thread(target=script, daemon=True)
    t.start()
    axis = axis_from_table("pan", section(dict(driver="modbus-tcp", host="127.0.0.1", port=port)))
    with pytest.raises(FirmwareVersionError, match="protocol 1.9 \\(firmware 1.4\\)"):
        axis.enable()
    server.close()
    t.join(1.0)
    assert len(seen) == 1 and seen[0][5:] == " 00 00 00 06 01 03 00 00 00 02"
