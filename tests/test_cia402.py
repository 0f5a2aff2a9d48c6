"""CiA 402 driver against the emulated drive, through canopen and python-can's virtual bus.

Each test uses its own virtual channel. The plant is the physical truth the driver never sees.
"""
from __future__ import annotations

import math
import itertools
import threading
import time

import can
import pytest

from axis_helpers import assert_stopped, stop_while_waiting

from acr.daemon.composition import axis_from_table
from acr.drivers.errors import (CommunicationError, DeviceFault, DriverConfigError, FirmwareVersionError,
                            LimitError, MotionTimeout)
from acr.twin.plant import AxisPlant
from acr.firmware_protocols.motion_profile import MotionLimits
from acr.firmware_protocols.cia402 import objects as cia
from acr.firmware_protocols.cia402.emulator import CiA402Emulator, CiA402EmulatorConfig

NODE = 3
INC_PER_M = 1e6                      # 1000 increments per mm
SPEED = 0.05                         # m/s
ACCEL = 0.2                          # m/s^2
FAULT_DEADLINE_S = 1.0               # brief: every injected fault reported within 1 s
_channels = itertools.count()


def cia402_axis(name: str, table: dict, networks=None):
    """A CiA 402 axis from a [rig.axes.NAME] table (the schema reads it: daemon/config_schema.py)."""
    return axis_from_table(name, {"driver": "cia402", **table}, networks=networks)


def section(channel: str, **overrides: object) -> dict:
    s = dict(interface="virtual", channel=channel, node_id=NODE, kind="linear", increments_per_mm=1000,
             travel_min_mm=-50, travel_max_mm=200, speed_mm_s=SPEED * 1e3, accel_mm_s2=ACCEL * 1e3,
             heartbeat_ms=50, sdo_timeout_s=0.2, following_error_window_mm=0.5)
    s.update(overrides)
    return s


# For tests not about fault timing: a heartbeat and an SDO timeout that ride out a scheduling
# hiccup of the loaded test machine (fresh-clone runs saw a heartbeat judged lost after 346 ms
# and after 603 ms, against the 50 ms x 3 limit).
TOLERANT = dict(heartbeat_ms=500, sdo_timeout_s=1.0)


def _enabled_axis(request, **overrides):
    """(emulator, axis, plant) on a fresh virtual channel; the axis is enabled."""
    channel = f"cia402-{request.node.name}-{next(_channels)}"
    plant = AxisPlant("x", MotionLimits(max_speed=0.5, max_accel=2.0), 0.0)
    emu = CiA402Emulator(channel, NODE, plant, CiA402EmulatorConfig(INC_PER_M, switch_position=-0.005)).start()
    axis = cia402_axis("x", section(channel, **overrides))
    axis.enable()
    yield emu, axis, plant
    axis.shutdown()
    emu.stop()


@pytest.fixture
def rig(request):
    """An enabled axis with TOLERANT timings: for tests not about fault timing."""
    yield from _enabled_axis(request, **TOLERANT)


@pytest.fixture
def tight_rig(request):
    """An enabled axis with the 50 ms heartbeat and 0.2 s SDO timeout the fault-timing tests
    compute their deadlines from."""
    yield from _enabled_axis(request)


def test_enable_move_reaches_target_in_profile_time(rig):
    emu, axis, plant = rig
    st = axis.status()
    assert st.enabled and not st.fault and st.in_position
    t0 = time.monotonic()
    axis.move_to(0.02)
    axis.wait_in_position(5.0)
    elapsed = time.monotonic() - t0
    # by hand: 20 mm at 50 mm/s, 200 mm/s^2 reaches cruise (d > v^2/a = 12.5 mm): d/v + v/a
    expected = 0.02 / 0.05 + 0.05 / 0.2                          # 0.65 s
    assert (SPEED, ACCEL) == (0.05, 0.2)
    assert expected <= elapsed + 0.02 and elapsed < expected + FAULT_DEADLINE_S   # physics below, a deadline above
    assert axis.position() == pytest.approx(0.02, abs=1e-6)
    assert plant.position() == pytest.approx(0.02, abs=1e-9)
    assert axis.status().in_position


def test_homing_current_position_sets_zero_without_moving(rig):
    emu, axis, plant = rig
    axis.move_to(0.004)
    axis.wait_in_position(2.0)
    axis.home(2.0)                      # method 37: this position reads the home offset (0)
    assert axis.position() == pytest.approx(0.0, abs=1e-6)
    assert plant.position() == pytest.approx(0.004, abs=1e-9)
    assert axis.status().homed
    axis.move_to(0.001)
    axis.wait_in_position(2.0)
    assert plant.position() == pytest.approx(0.005, abs=1e-9)


def test_homing_switch_search_moves_to_switch():
    channel = f"cia402-switch-{next(_channels)}"
    plant = AxisPlant("x", MotionLimits(0.5, 2.0), 0.01)
    with CiA402Emulator(channel, NODE, plant, CiA402EmulatorConfig(INC_PER_M, switch_position=-0.005)):
        with cia402_axis("x", section(channel, homing_method=17, homing_speed_mm_s=50, **TOLERANT)) as axis:
            axis.enable()
            t0 = time.monotonic()
            axis.home(3.0)
            # 15 mm at 50 mm/s, 200 mm/s^2: d/v + v/a = 0.3 + 0.25 s
            assert time.monotonic() - t0 >= 0.55 - 0.02
            assert plant.position() == pytest.approx(-0.005, abs=1e-9)
            assert axis.position() == pytest.approx(0.0, abs=1e-6)


def test_homing_without_switch_is_a_device_fault():
    channel = f"cia402-noswitch-{next(_channels)}"
    plant = AxisPlant("x", MotionLimits(0.5, 2.0), 0.01)
    with CiA402Emulator(channel, NODE, plant, CiA402EmulatorConfig(INC_PER_M, switch_position=None)):
        with cia402_axis("x", section(channel, homing_method=17, **TOLERANT)) as axis:
            axis.enable()
            with pytest.raises(DeviceFault) as exc:
                axis.home(2.0)
            assert exc.value.code == cia.ERR_HOMING
            assert "axis x" in str(exc.value) and f"node {NODE}" in str(exc.value)


def test_limits_refused_before_motion(rig):
    emu, axis, plant = rig
    with pytest.raises(LimitError, match="axis x"):
        axis.move_to(0.25)
    time.sleep(0.05)
    assert plant.target() == 0.0 and not plant.is_moving()


def test_drive_software_limit_is_a_second_guard(rig):
    """A target the driver would accept but the drive's 0x607D refuses: a fault, no motion."""
    emu, axis, plant = rig
    axis._write(cia.SOFTWARE_POSITION_LIMIT, 10_000, cia.SW_LIMIT_MAX)     # 10 mm on the drive
    with pytest.raises(DeviceFault) as exc:
        axis.move_to(0.02)
        axis.wait_in_position(1.0)
    assert exc.value.code == cia.ERR_SOFTWARE_LIMIT
    assert plant.target() == 0.0


def test_motion_timeout_halts(rig):
    emu, axis, plant = rig
    axis.move_to(0.2)
    t0 = time.monotonic()
    with pytest.raises(MotionTimeout, match="target 0.2"):
        axis.wait_in_position(0.3)
    assert 0.3 <= time.monotonic() - t0 < 0.3 + FAULT_DEADLINE_S
    assert_stopped(plant)
    assert 0.0 < plant.position() < 0.02


def test_stop_from_another_thread_ends_the_wait(rig):
    """AxesRig stops every axis from its own threads while another thread waits on this one."""
    emu, axis, plant = rig
    axis.move_to(0.2)
    errors, elapsed = stop_while_waiting(axis)
    assert elapsed < FAULT_DEADLINE_S
    assert len(errors) == 1 and isinstance(errors[0], MotionTimeout) and "halted at" in str(errors[0])
    assert_stopped(plant)
    assert axis.position() == pytest.approx(plant.position(), abs=1e-6)
    axis.move_to(0.0)                                       # the halt does not stick
    axis.wait_in_position(5.0)
    assert plant.position() == pytest.approx(0.0, abs=1e-9)


def test_stop_races_a_probing_wait_many_times(rig, monkeypatch):
    """stop() from one thread while another thread's wait probes over SDO, again and again.

    The waiter probes every 2 ms (instead of SDO_PROBE_S) so that stop()'s SDO write and read
    overlap its probes; an unserialised SDO client mixes up the two transfers' answers."""
    import random

    import acr.drivers.axes.cia402 as driver
    monkeypatch.setattr(driver, "SDO_PROBE_S", 0.002)
    emu, axis, plant = rig
    rnd = random.Random(7)
    for i in range(25):
        target = 0.2 if i % 2 == 0 else -0.04
        axis.move_to(target)
        outcome: list[BaseException | None] = []

        def wait() -> None:
            try:
                axis.wait_in_position(5.0)
                outcome.append(None)
            except BaseException as exc:  # noqa: BLE001 - handed to the test thread
                outcome.append(exc)
        t = threading.Thread(target=wait)
        t.start()
        time.sleep(rnd.uniform(0.0, 0.03))
        t0 = time.monotonic()
        axis.stop()                                   # must not raise (no retry in AxesRig)
        t.join(2.0)
        assert not t.is_alive() and time.monotonic() - t0 < FAULT_DEADLINE_S, f"iteration {i}"
        assert isinstance(outcome[0], MotionTimeout) and "halted at" in str(outcome[0]), f"iteration {i}: {outcome}"
        assert not plant.is_moving() and abs(plant.position() - target) > 1e-3
        assert axis.position() == pytest.approx(plant.position(), abs=1e-6)
    axis.move_to(0.0)                                 # and the axis still moves afterwards
    axis.wait_in_position(5.0)
    assert plant.position() == pytest.approx(0.0, abs=1e-9)


def test_mode_switch_waits_for_standstill(rig):
    """A mode change in Operation enabled is accepted only with 'target reached' (CiA 402); the
    drive refuses it mid-move with abort 0x08000022 and the driver waits instead of failing."""
    emu, axis, plant = rig
    axis.move_to(0.01)                                # 0.1 mm ... 10 mm at 50 mm/s: ~0.45 s
    with pytest.raises(DeviceFault) as exc:
        axis._write(cia.MODES_OF_OPERATION, int(cia.OpMode.HOMING))
    assert exc.value.code == 0x08000022
    t0 = time.monotonic()
    axis.home(3.0)                                    # waits for the end of the move, then homes
    # 10 mm < v^2/a = 12.5 mm: triangular, 2 sqrt(d/a) = 2 sqrt(0.05) = 0.447 s
    assert time.monotonic() - t0 >= 2 * math.sqrt(0.01 / 0.2) - 0.1
    assert plant.position() == pytest.approx(0.01, abs=1e-9) and axis.position() == pytest.approx(0.0, abs=1e-6)


def test_enable_right_after_a_stop_needs_no_sleep():
    """The settle time after a halt: enable() and home() wait for standstill themselves."""
    channel = f"cia402-settle-{next(_channels)}"
    plant = AxisPlant("x", MotionLimits(max_speed=0.5, max_accel=2.0, settle_s=0.2), 0.0)
    with CiA402Emulator(channel, NODE, plant, CiA402EmulatorConfig(INC_PER_M)):
        with cia402_axis("x", section(channel, **TOLERANT)) as axis:
            axis.enable()
            axis.move_to(0.1)
            time.sleep(0.1)
            axis.stop()
            axis._halt_quietly()                      # a second halt at standstill: no new settling
            axis.enable()
            t0 = time.monotonic()
            axis.home(2.0)
            assert time.monotonic() - t0 < FAULT_DEADLINE_S
            axis.enable()
            axis.move_to(0.01)
            axis.wait_in_position(3.0)
            assert axis.position() == pytest.approx(0.01, abs=1e-6)


def test_arrival_tpdo_never_waits_for_the_event_timer():
    """'Target reached' is sent when it becomes true, also when the motion ends while a periodic
    TPDO is being sent: no arrival is late by the event timer (2 heartbeats = 400 ms here).

    Each TPDO takes 4 ms to send (a slow drive CPU) and one goes out every 10 ms, so the end of
    most moves falls into a send."""
    channel = f"cia402-arrival-{next(_channels)}"
    plant = AxisPlant("x", MotionLimits(max_speed=0.5, max_accel=2.0), 0.0)
    with CiA402Emulator(channel, NODE, plant, CiA402EmulatorConfig(INC_PER_M, motion_update_s=0.01)) as emu:
        send = emu.network.send_message

        def slow_send(can_id: int, data: bytes, remote: bool = False) -> None:
            if can_id == 0x180 + NODE:
                time.sleep(0.004)
            send(can_id, data, remote)
        emu.network.send_message = slow_send
        with cia402_axis("x", section(channel, heartbeat_ms=200)) as axis:
            axis.enable()
            late = []
            pos = 0.0
            for i in range(30):
                target = 0.0005 * (1 + i % 7) * (1 if i % 2 == 0 else -1) + pos
                t0 = time.monotonic()
                axis.move_to(target)
                axis.wait_in_position(3.0)
                # 0.5 .. 3.5 mm, all below v^2/a = 12.5 mm: triangular profiles, 2 sqrt(d/a)
                late.append(time.monotonic() - t0 - 2 * math.sqrt(abs(target - pos) / ACCEL))
                pos = target
            assert max(late) < FAULT_DEADLINE_S / 2, [round(x, 3) for x in late]   # no per-move stall


def test_axes_on_one_channel_share_one_network():
    """Two drives on one channel: one bus and notifier for both (CanNetworkPool); one axis
    losing its drive and reconnecting leaves the other moving; the last shutdown closes the bus."""
    from acr.drivers.axes.can_network import CanNetworkPool

    channel = f"cia402-shared-{next(_channels)}"
    plants = [AxisPlant(n, MotionLimits(max_speed=0.5, max_accel=2.0), 0.0) for n in ("x", "y")]
    emus = [CiA402Emulator(channel, node, p, CiA402EmulatorConfig(INC_PER_M)).start()
            for node, p in zip((1, 2), plants)]
    pool = CanNetworkPool()
    try:
        x = cia402_axis("x", section(channel, node_id=1, **TOLERANT), pool)
        y = cia402_axis("y", section(channel, node_id=2, **TOLERANT), pool)
        x.enable()
        y.enable()
        assert x._network is y._network and pool.get("virtual", channel, 500_000, 0.25).users == 2
        with pytest.raises(DriverConfigError, match=r"\[z\] option 'node_id' = 2: used by another axis"):
            cia402_axis("z", section(channel, node_id=2), pool).connect()
        x.move_to(0.02)
        y.move_to(-0.02)
        x.wait_in_position(3.0)
        y.wait_in_position(3.0)
        assert plants[0].position() == pytest.approx(0.02, abs=1e-9)
        assert plants[1].position() == pytest.approx(-0.02, abs=1e-9)
        # x's drive drops off the bus during a move of both; y is not disturbed
        x.move_to(0.0)
        y.move_to(0.02)
        emus[0].inject_off_bus()
        with pytest.raises(CommunicationError, match="node 1: (heartbeat lost|SDO read)"):   # whichever first
            x.wait_in_position(3.0)
        emus[0].clear_injections()
        x.enable()                                   # leaves and rejoins the shared network
        y.wait_in_position(3.0)
        assert plants[1].position() == pytest.approx(0.02, abs=1e-9)
        x.move_to(0.01)
        x.wait_in_position(3.0)
        assert plants[0].position() == pytest.approx(0.01, abs=1e-9)
        bus = x._network.bus
        x.shutdown()
        y.move_to(0.0)                               # the bus stays open for y
        y.wait_in_position(3.0)
        assert plants[1].position() == pytest.approx(0.0, abs=1e-9)
        y.shutdown()
        assert pool.get("virtual", channel, 500_000, 0.25).users == 0
        with pytest.raises(can.CanOperationError):
            bus.send(can.Message(arbitration_id=0x601, data=bytes(8)))     # closed
    finally:
        for e in emus:
            e.stop()


def test_one_channel_one_bitrate():
    from acr.drivers.axes.can_network import CanNetworkPool

    pool = CanNetworkPool()
    a = pool.get("socketcan", "can0", 500_000, 0.25, axis="x")
    assert pool.get("socketcan", "can0", 500_000, 0.25, axis="y") is a
    assert pool.get("socketcan", "can1", 250_000, 0.25, axis="z") is not a
    with pytest.raises(DriverConfigError, match=r"\[y\] option 'bitrate' = 250000: another axis on socketcan:can0 uses 500000"):
        pool.get("socketcan", "can0", 250_000, 0.25, axis="y")
    assert a.users == 0                                # nothing opened before an axis connects


def test_sdo_abort_code_is_kept(rig):
    emu, axis, plant = rig
    with pytest.raises(DeviceFault) as exc:
        axis._write(cia.MODES_OF_OPERATION, 3)                # profile velocity: not supported
    assert exc.value.code == 0x06090030 and "0x6060" in str(exc.value)
    with pytest.raises(DeviceFault) as exc:
        axis._write(cia.STATUSWORD, 0)                        # read-only object
    assert exc.value.code == 0x06010002



def test_injected_fault_reports_emcy_code_and_stops(rig):
    emu, axis, plant = rig
    axis.move_to(0.1)
    time.sleep(0.2)
    t0 = time.monotonic()
    emu.inject_fault(cia.ERR_DRIVE_TEMPERATURE)
    with pytest.raises(DeviceFault) as exc:
        axis.wait_in_position(5.0)
    assert time.monotonic() - t0 < FAULT_DEADLINE_S
    assert exc.value.code == 0x4310 and "temperature" in str(exc.value)
    assert "axis x" in str(exc.value) and f"node {NODE}" in str(exc.value)
    assert_stopped(plant)
    assert 0.0 < plant.position() < 0.1
    # fault reset through enable(), then the axis moves again
    axis.enable()
    axis.move_to(0.0)
    axis.wait_in_position(5.0)
    assert plant.position() == pytest.approx(0.0, abs=1e-9)


def test_stall_trips_following_error(rig):
    emu, axis, plant = rig
    axis.move_to(0.1)
    time.sleep(0.2)
    t0 = time.monotonic()
    emu.inject_stall()
    with pytest.raises(DeviceFault) as exc:
        axis.wait_in_position(5.0)
    # 0.5 mm window at up to 50 mm/s: trips within ~10 ms plus one update period
    assert time.monotonic() - t0 < FAULT_DEADLINE_S
    assert exc.value.code == cia.ERR_FOLLOWING_ERROR and "following error" in str(exc.value)
    assert_stopped(plant)


def test_off_bus_is_a_lost_heartbeat(tight_rig):
    emu, axis, plant = tight_rig
    axis.move_to(0.1)
    time.sleep(0.1)
    t0 = time.monotonic()
    emu.inject_off_bus()
    with pytest.raises(CommunicationError, match="heartbeat lost") as exc:
        axis.wait_in_position(5.0)
    # heartbeat 50 ms x 3 misses, or an SDO probe (0.2 s timeout) under way when it is missed
    assert time.monotonic() - t0 < FAULT_DEADLINE_S
    assert f"node {NODE}" in str(exc.value) and "axis x" in str(exc.value)
    assert_stopped(plant)
    with pytest.raises(CommunicationError):
        axis.enable()                                        # still silent
    emu.clear_injections()                                   # back on the bus
    axis.enable()
    axis.move_to(0.0)
    axis.wait_in_position(5.0)
    assert plant.position() == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("command,message", [(0x80, "left NMT OPERATIONAL"), (0x82, "drive rebooted")])
def test_nmt_state_change_reported(tight_rig, command, message):
    """The drive drops to pre-operational (PDOs stop) or reboots: seen in its heartbeat."""
    emu, axis, plant = tight_rig
    axis.move_to(0.1)
    time.sleep(0.1)
    t0 = time.monotonic()
    emu.inject_nmt(command)
    with pytest.raises(CommunicationError, match=message):
        axis.wait_in_position(5.0)
    assert time.monotonic() - t0 < FAULT_DEADLINE_S                     # brief: reported within 1 s
    assert_stopped(plant)                                  # the drive's own reaction
    axis.enable()                                           # reconnects and reconfigures
    axis.move_to(0.0)
    axis.wait_in_position(5.0)
    assert plant.position() == pytest.approx(0.0, abs=1e-9)


def test_tpdo_silence_is_a_pdo_timeout(tight_rig):
    emu, axis, plant = tight_rig
    axis.move_to(0.15)
    time.sleep(0.1)
    t0 = time.monotonic()
    emu.inject_pdo_silence()
    with pytest.raises(CommunicationError, match="TPDO1 timeout") as exc:
        axis.wait_in_position(5.0)
    # PDO_MISSES x event timer (TPDO_EVENT_TIMER_HEARTBEATS x 50 ms), counted from the last TPDO
    # (sent <= one event timer before the injection)
    from acr.drivers.axes.cia402 import PDO_MISSES, TPDO_EVENT_TIMER_HEARTBEATS

    timer_s = TPDO_EVENT_TIMER_HEARTBEATS * 0.05
    limit_s = PDO_MISSES * timer_s
    assert limit_s - timer_s - 0.01 < time.monotonic() - t0 < limit_s + FAULT_DEADLINE_S
    assert "axis x" in str(exc.value)
    assert_stopped(plant)                                     # the halt RPDO still gets through


def test_late_answers_time_out(tight_rig):
    emu, axis, plant = tight_rig
    emu.inject_late()
    t0 = time.monotonic()
    with pytest.raises(CommunicationError, match="SDO read 0x6064") as exc:
        axis.position()
    assert 0.19 < time.monotonic() - t0 < 0.2 + FAULT_DEADLINE_S         # sdo_timeout_s = 0.2
    assert "axis x" in str(exc.value)
    emu.clear_injections()
    time.sleep(emu.config.late_delay_s)                      # the late answer arrives and is dropped
    assert axis.position() == pytest.approx(0.0, abs=1e-6)


def test_late_sdo_noticed_during_a_move(tight_rig):
    """PDOs still flow, SDO answers are late: the probe during the wait reports it and halts."""
    emu, axis, plant = tight_rig
    axis.move_to(0.15)
    time.sleep(0.1)
    t0 = time.monotonic()
    emu.inject_late()
    with pytest.raises(CommunicationError, match="No SDO response") as exc:
        axis.wait_in_position(5.0)
    assert time.monotonic() - t0 < FAULT_DEADLINE_S                          # probe period + SDO timeout: 0.45 s
    assert f"node {NODE}" in str(exc.value) and "axis x" in str(exc.value)
    assert_stopped(plant)
    assert plant.position() < 0.1


def test_garbage_pdo_stops_the_axis(tight_rig):
    emu, axis, plant = tight_rig
    axis.move_to(0.1)
    time.sleep(0.1)
    t0 = time.monotonic()
    emu.inject_garbage()
    with pytest.raises(CommunicationError, match="malformed TPDO1: 3 bytes") as exc:
        axis.wait_in_position(5.0)
    assert time.monotonic() - t0 < FAULT_DEADLINE_S
    assert f"node {NODE}" in str(exc.value)
    assert_stopped(plant)                                   # the halt RPDO still got through
    with pytest.raises(CommunicationError):
        axis._read(cia.STATUSWORD)                           # garbage SDO answers too


@pytest.mark.parametrize("revision,message", [(cia.encode_revision(2, 0), "protocol 2.0"),
                                              (cia.encode_revision(1, 1), "protocol 1.1")])
def test_version_mismatch_refused_at_connect(revision, message):
    channel = f"cia402-version-{next(_channels)}"
    plant = AxisPlant("x", MotionLimits(0.5, 2.0))
    with CiA402Emulator(channel, NODE, plant, CiA402EmulatorConfig(INC_PER_M, revision=revision)):
        axis = cia402_axis("x", section(channel))
        with pytest.raises(FirmwareVersionError, match=message):
            axis.enable()
        axis.shutdown()


def test_no_drive_on_the_bus():
    axis = cia402_axis("x", section(f"cia402-empty-{next(_channels)}"))
    with pytest.raises(CommunicationError, match="SDO read 0x1018:01"):
        axis.enable()
    axis.shutdown()


@pytest.mark.parametrize("key,value,message", [
    ("node_id", 128, r"^\[x\] option 'node_id' = 128: must be <= 127$"),
    ("interface", "usb", r"^\[x\] option 'interface' = 'usb': not one of "),
    ("speed_mm", 3.0, r"^\[x\] option 'speed_mm' = 3: unknown key"),
    ("homing_method", 1, r"^\[x\] option 'homing_method' = 1: not one of "),
    ("travel_max_mm", -60, r"^\[x\] option 'travel_min_mm' = -?\d+: must be below travel_max_mm$"),
])
def test_bad_config_names_the_key(key, value, message):
    with pytest.raises(DriverConfigError, match=message):
        cia402_axis("x", section("unused", **{key: value}))


def test_config_rotary_units():
    axis = cia402_axis("pan", dict(interface="virtual", channel="unused", node_id=4, kind="rotary",
                                              increments_per_deg=1000, travel_min_deg=-90, travel_max_deg=90,
                                              speed_deg_s=10, accel_deg_s2=40))
    assert axis.settings.increments_per_unit == pytest.approx(1000 * 180 / 3.141592653589793)
    assert axis.limits.high == pytest.approx(3.141592653589793 / 2)


def test_eds_agrees_with_objects_module():
    """The wire definition is declared once: the EDS defaults match objects.py."""
    import canopen
    od = canopen.import_od(str(cia.EDS_PATH), NODE)
    for name in ("CONTROLWORD", "STATUSWORD", "MODES_OF_OPERATION", "MODES_OF_OPERATION_DISPLAY", "POSITION_ACTUAL",
                 "TARGET_POSITION", "PROFILE_VELOCITY", "PROFILE_ACCELERATION", "PROFILE_DECELERATION",
                 "HOMING_METHOD", "HOMING_SPEEDS", "HOMING_ACCELERATION", "SOFTWARE_POSITION_LIMIT",
                 "FOLLOWING_ERROR_WINDOW", "ERROR_CODE", "HEARTBEAT_PRODUCER", "IDENTITY", "HOME_OFFSET"):
        assert getattr(cia, name) in od, name
    assert od[cia.IDENTITY][cia.IDENTITY_VENDOR].default == cia.VENDOR_ID
    assert od[cia.IDENTITY][cia.IDENTITY_PRODUCT].default == cia.PRODUCT_CODE
    assert od[cia.IDENTITY][cia.IDENTITY_REVISION].default == cia.encode_revision(cia.PROTOCOL_MAJOR, cia.PROTOCOL_MINOR)
    assert tuple(od[cia.RPDO1_MAP][i].default for i in (1, 2)) == cia.RPDO1_MAPPING
    assert tuple(od[cia.TPDO1_MAP][i].default for i in (1, 2)) == cia.TPDO1_MAPPING
    assert od[cia.TPDO1_COMM][1].default == 0x180 + NODE and od[cia.RPDO1_COMM][1].default == 0x200 + NODE
    assert od[cia.HOMING_METHOD].default in cia.SUPPORTED_HOMING_METHODS


# -- scripted byte transcripts (canopen's test_sdo.py style) -------------------------------------
class Script:
    """The other end of a virtual channel: asserts each frame the driver sends, answers it."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)

    def expect(self, can_id: int, data: str, reply: tuple[int, str] | None = None) -> None:
        deadline = time.monotonic() + 1.0
        while True:
            msg = self.bus.recv(timeout=max(0.0, deadline - time.monotonic()))
            assert msg is not None, f"no frame 0x{can_id:03X} {data}"
            if msg.arbitration_id == 0x000 and can_id != 0x000:
                continue                                    # NMT broadcasts we do not script
            break
        assert (msg.arbitration_id, msg.data.hex(" ")) == (can_id, data)
        if reply is not None:
            self.bus.send(can.Message(arbitration_id=reply[0], data=bytes.fromhex(reply[1]), is_extended_id=False))


def test_transcript_identity_and_version_refusal():
    """The exact frames of the identity check: node 3 answers protocol 2.0 and is refused."""
    channel = f"cia402-script-{next(_channels)}"
    script = Script(channel)
    axis = cia402_axis("x", section(channel))
    errors: list[BaseException] = []

    def run() -> None:
        try:
            axis.enable()
        except BaseException as exc:  # noqa: BLE001 - handed to the test thread
            errors.append(exc)
    t = threading.Thread(target=run)
    t.start()
    script.expect(0x000, "80 03")                                                   # NMT pre-op, node 3
    script.expect(0x603, "40 18 10 01 00 00 00 00", (0x583, "43 18 10 01 52 1c 0a 00"))  # vendor
    script.expect(0x603, "40 18 10 02 00 00 00 00", (0x583, "43 18 10 02 02 04 00 00"))  # product
    script.expect(0x603, "40 18 10 03 00 00 00 00", (0x583, "43 18 10 03 00 00 02 00"))  # rev 2.0
    t.join(2.0)
    axis.shutdown()
    script.bus.shutdown()
    assert len(errors) == 1 and isinstance(errors[0], FirmwareVersionError)
    assert "drive protocol 2.0" in str(errors[0])


def test_transcript_emulator_sdo_and_rpdo():
    """Raw frames to the emulated drive: statusword upload, mode download, enable over RPDO1."""
    channel = f"cia402-raw-{next(_channels)}"
    plant = AxisPlant("x", MotionLimits(0.5, 2.0))
    with CiA402Emulator(channel, NODE, plant, CiA402EmulatorConfig(INC_PER_M)):
        script = Script(channel)
        try:
            # statusword 0x0260: switch on disabled (0x40) | quick stop off (0x20) | remote (0x200)
            script.bus.send(can.Message(arbitration_id=0x603, data=bytes.fromhex("40 41 60 00 00 00 00 00"),
                                        is_extended_id=False))
            script.expect(0x583, "4b 41 60 00 60 02 00 00")
            # modes of operation := 1 (expedited, 1 byte) -> download response
            script.bus.send(can.Message(arbitration_id=0x603, data=bytes.fromhex("2f 60 60 00 01 00 00 00"),
                                        is_extended_id=False))
            script.expect(0x583, "60 60 60 00 00 00 00 00")
            # mode 3 (profile velocity) is not supported: abort 0x06090030
            script.bus.send(can.Message(arbitration_id=0x603, data=bytes.fromhex("2f 60 60 00 03 00 00 00"),
                                        is_extended_id=False))
            script.expect(0x583, "80 60 60 00 30 00 09 06")
            script.bus.send(can.Message(arbitration_id=0x000, data=bytes([0x01, NODE]), is_extended_id=False))
            for cw, sw in ((0x06, "31 02"), (0x07, "33 02"), (0x0F, "37 06")):   # 0x0231, 0x0233, 0x0637
                script.bus.send(can.Message(arbitration_id=0x203, data=bytes([cw, 0, 0, 0, 0, 0]),
                                            is_extended_id=False))
                deadline = time.monotonic() + 1.0
                while True:                                  # skip heartbeats and older TPDOs
                    msg = script.bus.recv(timeout=max(0.0, deadline - time.monotonic()))
                    assert msg is not None
                    if msg.arbitration_id == 0x183 and msg.data[:2].hex(" ") == sw:
                        assert msg.data[2:].hex(" ") == "00 00 00 00"
                        break
        finally:
            script.bus.shutdown()


class _LateWake:
    """Stands in for the heartbeat watcher's stop event: once armed, the watcher's next wait lasts
    until the test releases it (its thread starved by a loaded host)."""

    def __init__(self, event: threading.Event) -> None:
        self.event = event
        self.armed = False
        self.entered = threading.Event()
        self.release = threading.Event()

    def arm(self) -> None:
        self.entered.clear()
        self.release.clear()
        self.armed = True
        assert self.entered.wait(2.0)                 # the watcher now sleeps in an armed wait

    def wait(self, timeout: float | None = None) -> bool:
        if self.armed:
            self.armed = False
            self.entered.set()
            self.release.wait(5.0)
            return self.event.is_set()
        return self.event.wait(timeout)

    def set(self) -> None:
        self.event.set()
        self.release.set()

    def clear(self) -> None:
        self.event.clear()


def test_a_late_heartbeat_watcher_rechecks_before_it_judges(tight_rig, monkeypatch):
    """The watcher wakes 0.5 s late (host starved) just as a 0.5 s TPDO silence ends: it
    re-checks before judging, and the move goes on to its target. The same late wake into a
    silence that lasts is reported after the re-check (a real loss is never hidden)."""
    import acr.drivers.axes.cia402 as driver

    monkeypatch.setattr(driver, "WATCHER_LATE_RECHECK_S", 0.2)   # 4 event timers after the resume
    emu, axis, plant = tight_rig
    late = _LateWake(axis._watch_stop)
    axis._watch_stop = late
    axis.move_to(0.15)
    late.arm()
    emu.inject_pdo_silence()
    time.sleep(0.5)
    emu.clear_injections()
    late.release.set()                 # wakes into the silence, before the next TPDO
    axis.wait_in_position(5.0)
    assert plant.position() == pytest.approx(0.15, abs=1e-9)
    axis.move_to(0.0)
    late.arm()
    emu.inject_pdo_silence()
    time.sleep(0.5)
    t0 = time.monotonic()
    late.release.set()
    with pytest.raises(CommunicationError, match="TPDO1 timeout"):
        axis.wait_in_position(5.0)
    assert time.monotonic() - t0 < 0.2 + FAULT_DEADLINE_S
