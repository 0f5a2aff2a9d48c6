"""The emulated rig: real drivers (CiA402Axis, ModbusAxis, TriggerBoard) over the protocol
emulators on a python-can virtual channel, Modbus TCP on 127.0.0.1 and a pty; the factory."""
from __future__ import annotations

import math
import threading
import time

import cv2
import numpy as np
import pytest

from acr.daemon.emulated_rig import EmulatedRig
from acr.drivers.errors import CommunicationError, DeviceFault, DriverConfigError, DriverError, LimitError
from acr.daemon.composition import build_rig
from acr.estimation.geometry import Pose, rotvec_to_R
from acr.firmware_protocols.trigger.emulator import TriggerBoardEmulator, TriggerFault

SEED = 3


@pytest.fixture(scope="module")
def rig():
    r = EmulatedRig(seed=SEED)
    yield r
    r.shutdown()


@pytest.fixture
def clean(rig):
    """Each test starts at the reference pose and leaves healthy, enabled devices behind."""
    rig.move_axes({n: 0.0 for n in rig.axes}, timeout=10.0)
    yield rig
    for emu in rig.emulators.values():
        emu.clear_injections()
    rig.trigger_emulator.set_fault(TriggerFault.NONE)
    # Re-enable at once (clears the faults): enable() waits for standstill itself where a drive
    # is still settling after its halt.
    rig.enable_all()


def _moving(rig) -> list[str]:
    return [n for n in rig.axes if rig.stage.plant(n).is_moving()]


def test_moves_drive_the_stage_plants(clean):
    rig = clean
    T_ee_new = Pose(rotvec_to_R([0.01, -0.02, 0.005]), [0.003, -0.002, 0.004])
    T0 = rig.chain.forward(rig.axis_positions())
    rep = rig.move_relative(T_ee_new, timeout=10.0)
    assert rep.unexecuted is None and rep.seconds < 1.5
    phys = rig.stage.positions()
    for n, target in rep.target_positions.items():
        j = rig.chain.joint(n)
        m = rig.scene.rig.motion[n]
        # the load ends within the stage's positioning error (backlash/2 + 5 sigma) of the target
        assert abs(phys[n] - target) < m.backlash / 2 + 5 * m.repeatability + (1e-6 if j.kind.value == "linear" else 2e-5)
    T1 = rig.chain.forward(rep.reached_positions)
    assert np.linalg.norm(T1.t - (T0 @ T_ee_new).t) < 2e-5
    # the drives report the encoder (target to one increment), not the load: the stage's
    # positioning error stays invisible to the controller, as on the twin
    for n in ("x", "y", "z"):
        plant = rig.stage.plant(n)
        assert rep.reached_positions[n] == pytest.approx(plant.encoder_position(), abs=1.01e-6)
        assert phys[n] - rep.reached_positions[n] == pytest.approx(plant.positioning_error(), abs=1.01e-6)
    # backlash/2 = 5 um plus 5 um sigma: the difference is visible on at least one axis
    assert max(abs(rig.stage.plant(n).positioning_error()) for n in ("x", "y", "z")) > 2e-6


def test_capture_is_rendered_at_the_stage_pose(clean):
    rig = clean
    rig.move_axes({"x": 0.004, "yaw": math.radians(1.0)}, timeout=10.0)
    frame = rig.capture(timeout=15.0)
    T_true = rig.stage.T_world_cam()
    assert frame.sequence == rig.trigger_emulator.trigger_count
    seed = int(np.random.SeedSequence([SEED, frame.sequence]).generate_state(1)[0])
    direct = rig.renderer.render(T_true, "reference", seed).image
    assert np.array_equal(frame.image, direct)
    # 1 mm away the image is measurably different: the comparison above can fail
    off = rig.renderer.render(T_true @ Pose(np.eye(3), [0.001, 0, 0]), "reference", seed).image
    assert np.mean(np.abs(off.astype(int) - direct.astype(int))) > 1.0


def test_lighting_epoch_changes_the_image(clean):
    rig = clean
    a = rig.capture(timeout=15.0)
    rig.set_epoch("inspection")
    try:
        b = rig.capture(timeout=15.0)
    finally:
        rig.set_epoch("reference")
    assert np.mean(np.abs(a.image.astype(int) - b.image.astype(int))) > 3.0
    with pytest.raises(DriverError, match="unknown epoch 'dusk'"):
        rig.set_epoch("dusk")


def test_limits_refused_before_any_axis_moves(clean):
    rig = clean
    before = {n: rig.stage.plant(n).target() for n in rig.axes}
    with pytest.raises(LimitError, match="axis x: target 250 mm outside travel limits"):
        rig.move_axes({"y": 0.01, "x": 0.25})
    with pytest.raises(LimitError, match="axis pitch"):
        rig.move_relative(Pose(rotvec_to_R([math.radians(35), 0, 0]), [0, 0, 0]))
    assert {n: rig.stage.plant(n).target() for n in rig.axes} == before


def test_disturb_moves_through_the_drivers_and_true_error_grows(clean):
    rig = clean
    T_ref = rig.reference_T_world_cam()
    M = rig.disturb(11, translation_m=0.005, rotation_rad=math.radians(1.0))
    err_mm, err_deg = rig.true_error_to(T_ref)
    assert np.linalg.norm(M.t) == pytest.approx(0.005)
    assert 4.0 < err_mm < 30.0 and 0.9 < err_deg < 1.1


FAULTS = [
    # axis, injection, expected error class, words the message must contain
    # off bus: noticed by the heartbeat watchdog or by the driver's SDO probe, whichever first
    ("y", lambda e: e.inject_off_bus(), CommunicationError, ["node 2", ("heartbeat lost", "No SDO response")]),
    ("z", lambda e: e.inject_fault(), DeviceFault, ["node 3", "0x"]),
    ("x", lambda e: e.inject_stall(), DeviceFault, ["node 1", "ollowing"]),
    ("yaw", lambda e: e.inject_silent(), CommunicationError, ["Modbus TCP 127.0.0.1"]),
    ("pitch", lambda e: e.inject_fault(), DeviceFault, ["Modbus TCP 127.0.0.1", "fault"]),
    ("roll", lambda e: e.inject_stall(), DeviceFault, ["Modbus TCP 127.0.0.1", "ollowing"]),
]


@pytest.mark.parametrize("axis,inject,cls,words", FAULTS, ids=[f"{a}-{c.__name__}" for a, _, c, _ in FAULTS])
def test_fault_during_move_stops_all_axes_within_1s(clean, axis, inject, cls, words):
    rig = clean
    # ~1.6 s moves; the fault comes 0.25 s in, so every axis must end short of its target
    targets = {"x": 0.03, "y": -0.03, "z": 0.03, "yaw": math.radians(8), "pitch": math.radians(-8),
               "roll": math.radians(8)}
    injected = {}

    def do():
        injected["t"] = time.monotonic()
        inject(rig.emulators[axis])

    threading.Timer(0.25, do).start()
    with pytest.raises(cls) as ei:
        rig.move_axes(targets, timeout=10.0)
    dt = time.monotonic() - injected["t"]
    msg = str(ei.value)
    assert ei.value.axis == axis and f"axis {axis}" in msg
    for w in words:
        assert any(x in msg for x in (w if isinstance(w, tuple) else (w,))), msg
    # 1 s to notice, name and command the stop, plus the slowest axis' physical ramp to standstill
    # (the emulated drives decelerate on a fault reaction instead of freezing)
    ramp_s = max(rig.stage.plant(n).limits.max_speed / rig.stage.plant(n).limits.max_accel for n in targets)
    assert dt < 1.0 + ramp_s, f"{msg} after {dt:.2f} s (ramp {ramp_s:.2f} s)"
    time.sleep(0.05)
    assert _moving(rig) == []
    assert all(abs(rig.stage.plant(n).position() - targets[n]) > 1e-4 for n in targets)


def test_silent_trigger_board_fails_capture_naming_it(clean):
    rig = clean
    rig.trigger_emulator.set_fault(TriggerFault.SILENT)
    t0 = time.monotonic()
    with pytest.raises(CommunicationError, match=r"trigger board /dev/pts/\d+ \(emulated\): no reply to TRIGGER"):
        rig.capture(timeout=5.0)
    assert time.monotonic() - t0 < 1.0


# -- factory ------------------------------------------------------------------------------
def test_factory_config_errors_name_the_key(tmp_path):
    cases = [
        ({"type": "robot"}, "[rig] option 'type' = 'robot': not one of twin, emulated, hardware"),
        ({"type": "emulated", "sceen": "ci_small"}, "[rig] option 'sceen' = 'ci_small': unknown key"),
        ({"type": "emulated", "scene": "nowhere"}, "[rig] option 'scene' = 'nowhere': no shipped scene 'nowhere'"),
    ]
    hw = _hardware_config(tmp_path, channel="unused", modbus_port=1, trigger_port="/dev/null")
    bad_axis = _deep(hw, ["axes", "x", "speed_mm_sec"], 5)
    cases.append((bad_axis, "[rig.axes.x] option 'speed_mm_sec' = 5: unknown key"))
    cases.append((_deep(hw, ["axes", "yaw", "driver"], "ethercat"),
                  "[rig.axes.yaw] option 'driver' = 'ethercat': not one of cia402, modbus-tcp, modbus-rtu, twin"))
    cases.append((_deep(hw, ["camera", "fps"], 30), "[rig.camera] option 'fps' = 30: unknown key"))
    cases.append((_deep(hw, ["trigger", "parity"], "N"), "[rig.trigger] option 'parity' = 'N': unknown key"))
    cases.append((_deep(hw, ["axes", "w"], {"driver": "cia402"}), "[rig.axes] option 'w' = a table: not an axis of [rig.chain]"))
    cases.append((_deep(hw, ["axes", "yaw"], {"driver": "twin", "kind": "rotary", "travel_min_deg": -30,
                                               "travel_max_deg": 30, "speed_deg_s": 6, "accel_deg_s2": 20,
                                               "port": 502}),
                  "[rig.axes.yaw] option 'port' = 502: unknown key"))
    cases.append((_deep(hw, ["axes", "yaw"], {"driver": "twin", "kind": "linear", "travel_min_mm": -30,
                                               "travel_max_mm": 30, "speed_mm_s": 6, "accel_mm_s2": 20}),
                  "[rig.axes.yaw] option 'kind' = 'linear': does not match [rig.chain], which says 'rotary'"))
    cases.append((_deep(hw, ["home_on_start"], "maybe"), "[rig] option 'home_on_start' = 'maybe': not one of yes, no"))
    for section, message in cases:
        with pytest.raises(DriverConfigError) as ei:
            build_rig(section, base_dir=tmp_path)
        assert message in str(ei.value)


def _deep(d: dict, keys: list, value) -> dict:
    import copy

    out = copy.deepcopy(d)
    cur = out
    for k in keys[:-1]:
        cur = cur[k]
    cur[keys[-1]] = value
    return out


def _hardware_config(tmp_path, *, channel: str, modbus_port: int, trigger_port: str) -> dict:
    from acr.drivers.kinematics import KinematicChain

    (tmp_path / "shots").mkdir(exist_ok=True)
    (tmp_path / "K.json").write_text('{"K": [[500, 0, 31.5], [0, 500, 23.5], [0, 0, 1]], "width": 64, "height": 48}')
    chain = KinematicChain.default_config()
    chain["axes"] = [a for a in chain["axes"] if a["name"] in ("x", "yaw")]
    return {
        "type": "hardware",
        "chain": chain,
        "axes": {
            "x": {"driver": "cia402", "interface": "virtual", "channel": channel, "node_id": 5, "kind": "linear",
                  "increments_per_mm": 1000, "travel_min_mm": -200, "travel_max_mm": 200, "speed_mm_s": 25,
                  "accel_mm_s2": 60},
            "yaw": {"driver": "modbus-tcp", "host": "127.0.0.1", "port": modbus_port, "device_id": 1,
                    "travel_min_deg": -30, "travel_max_deg": 30, "speed_deg_s": 6, "accel_deg_s2": 20},
        },
        "camera": {"source": "hot-folder", "intrinsics": "K.json", "folder": "shots", "poll_ms": 20},
        "trigger": {"port": trigger_port, "baud": 115200},
    }


def test_factory_hardware_rig_against_the_emulators(tmp_path):
    """type = "hardware" with the real drivers, pointed at emulators instead of devices."""
    from acr.twin.plant import AxisPlant
    from acr.firmware_protocols.motion_profile import MotionLimits
    from acr.firmware_protocols.cia402.emulator import CiA402Emulator, CiA402EmulatorConfig
    from acr.firmware_protocols.modbus_stage.emulator import ModbusStageEmulator

    channel = f"factory-{time.monotonic_ns()}"
    px = AxisPlant("x", MotionLimits(0.025, 0.06, 0.05))
    pyaw = AxisPlant("yaw", MotionLimits(math.radians(6), math.radians(20), 0.05))
    img = np.full((48, 64, 3), 77, np.uint8)
    on_trigger = lambda count, t: cv2.imwrite(str(tmp_path / "shots" / f"capt{count:04d}.png"), img)  # noqa: E731
    with CiA402Emulator(channel, 5, px, CiA402EmulatorConfig(1e6)), ModbusStageEmulator(pyaw) as mb, \
            TriggerBoardEmulator(on_trigger) as trig:
        cfg = _hardware_config(tmp_path, channel=channel, modbus_port=mb.port, trigger_port=trig.port)
        with build_rig(cfg, base_dir=tmp_path) as rig:
            rep = rig.move_axes({"x": 0.002, "yaw": math.radians(1.0)}, timeout=5.0)
            frame = rig.capture(timeout=2.0)
        assert px.position() == pytest.approx(0.002, abs=2e-6)
        assert pyaw.position() == pytest.approx(math.radians(1.0), abs=2e-5)
        assert rep.reached_positions["x"] == pytest.approx(0.002, abs=2e-6)
        assert frame.sequence == 1 and int(frame.image[0, 0, 0]) == 77


def test_documented_hardware_example_passes_validation_and_fails_only_at_the_bus(tmp_path):
    """drivers/RIG_CONFIG.md's full example: every key is accepted; the first error is the
    missing CAN interface (no can0 here), naming the axis and the device."""
    import re
    import tomllib
    from pathlib import Path

    doc = (Path(__file__).resolve().parent.parent / "drivers" / "RIG_CONFIG.md").read_text()
    block = next(b for b in re.findall(r"```toml\n(.*?)```", doc, re.S) if 'type = "hardware"' in b)
    section = tomllib.loads(block)["rig"]
    (tmp_path / "camera").mkdir()
    (tmp_path / "camera" / "K.json").write_text('{"K": [[3000, 0, 2999.5], [0, 3000, 1999.5], [0, 0, 1]], '
                                                 '"width": 6000, "height": 4000}')
    section["camera"]["folder"] = str(tmp_path)
    with TriggerBoardEmulator() as trig:
        section["trigger"]["port"] = trig.port
        with pytest.raises(CommunicationError) as ei:
            build_rig(section, base_dir=tmp_path)
    assert ei.value.axis == "x" and "socketcan:can0 node 1" in str(ei.value)
    assert "cannot open CAN interface" in str(ei.value)
