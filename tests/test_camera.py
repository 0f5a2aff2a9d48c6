"""Camera = trigger board (emulator on a pty, real pyserial) + frame source; never a stale image."""
from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest

from acr.drivers.camera import HotFolderSource, TriggeredCamera, V4L2Source
from acr.drivers.errors import CaptureError, CommunicationError
from acr.drivers.trigger import TriggerBoard
from acr.estimation.camera_model import Intrinsics
from acr.estimation.geometry import Pose
from acr.firmware_protocols.trigger.emulator import TriggerBoardEmulator, TriggerFault
from acr.twin.camera import TwinFrameSource

W, H = 64, 48
K = Intrinsics(np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]]), W, H)


def _pattern(value: int) -> np.ndarray:
    img = np.zeros((H, W, 3), np.uint8)
    img[:, :, 0] = value
    img[value % H, :, 1] = 255
    return img


# -- twin source --------------------------------------------------------------------------
def test_twin_source_renders_the_pose_of_the_trigger_instant():
    pose = {"x": 0.0}

    def render(T_world_cam: Pose, epoch: int, seed: int) -> np.ndarray:
        time.sleep(0.01)                      # rendering takes time; the pose was snapshotted
        return _pattern(int(round(T_world_cam.t[0] * 1000)) + epoch)

    src = TwinFrameSource(render, lambda: Pose(np.eye(3), [pose["x"], 0, 0]), lambda: 3)
    with TriggerBoardEmulator(src.on_trigger) as emu, \
            TriggeredCamera(TriggerBoard(emu.port), src, K) as cam:
        pose["x"] = 0.010
        f1 = cam.capture(timeout=1.0)
        pose["x"] = 0.020
        f2 = cam.capture(timeout=1.0)
    assert int(f1.image[0, 0, 0]) == 13 and int(f2.image[0, 0, 0]) == 23
    assert (f1.sequence, f2.sequence) == (1, 2)
    assert 0 < f1.timestamp < f2.timestamp
    assert src.poses[2].t[0] == pytest.approx(0.020)


def test_twin_source_missing_render_is_capture_error_not_stale():
    def slow(T, e, s):
        time.sleep(0.5)
        return _pattern(1)

    src = TwinFrameSource(slow, Pose.identity, lambda: 0)
    with TriggerBoardEmulator(src.on_trigger) as emu, TriggeredCamera(TriggerBoard(emu.port), src, K) as cam:
        t0 = time.monotonic()
        with pytest.raises(CaptureError, match="twin renderer: no image for trigger 1"):
            cam.capture(timeout=0.1)
        assert time.monotonic() - t0 < 0.3
        f = cam.capture(timeout=2.0)           # the late image of trigger 1 is not returned for 2
        assert f.sequence == 2


def test_silent_trigger_board_fails_capture_naming_the_board():
    src = TwinFrameSource(lambda T, e, s: _pattern(0), Pose.identity, lambda: 0)
    with TriggerBoardEmulator(src.on_trigger) as emu, \
            TriggeredCamera(TriggerBoard(emu.port, reply_timeout_s=0.1), src, K) as cam:
        emu.set_fault(TriggerFault.SILENT)
        with pytest.raises(CommunicationError, match="trigger board /dev/pts"):
            cam.capture(timeout=1.0)


def test_wrong_image_size_is_capture_error():
    src = TwinFrameSource(lambda T, e, s: np.zeros((10, 10), np.uint8), Pose.identity, lambda: 0)
    with TriggerBoardEmulator(src.on_trigger) as emu, TriggeredCamera(TriggerBoard(emu.port), src, K) as cam:
        with pytest.raises(CaptureError, match="delivered 10x10, intrinsics are 64x48"):
            cam.capture(timeout=1.0)


# -- hot folder ---------------------------------------------------------------------------
def test_hot_folder_waits_for_complete_new_file_and_ignores_old(tmp_path):
    cv2.imwrite(str(tmp_path / "old.png"), _pattern(7))
    ok, png = cv2.imencode(".png", _pattern(42))
    data = png.tobytes()
    done = {}

    def dslr_write(count, board_time_s):          # the 'camera' writes slowly after the pulse
        def run():
            with open(tmp_path / f"capt{count:04d}.png", "wb") as f:
                for i in range(0, len(data), len(data) // 4 + 1):
                    f.write(data[i:i + len(data) // 4 + 1])
                    f.flush()
                    time.sleep(0.04)
            done["t"] = time.monotonic()
        threading.Thread(target=run, daemon=True).start()

    src = HotFolderSource(tmp_path, poll_s=0.02)
    with TriggerBoardEmulator(dslr_write) as emu, TriggeredCamera(TriggerBoard(emu.port), src, K) as cam:
        f = cam.capture(timeout=2.0)
        t_ret = time.monotonic()
    assert int(f.image[0, 0, 0]) == 42
    assert t_ret >= done["t"]                       # only after the writer finished


def test_hot_folder_without_new_file_is_capture_error(tmp_path):
    cv2.imwrite(str(tmp_path / "old.png"), _pattern(7))
    src = HotFolderSource(tmp_path, poll_s=0.02)
    with TriggerBoardEmulator() as emu, TriggeredCamera(TriggerBoard(emu.port), src, K) as cam:
        with pytest.raises(CaptureError, match=r"hot folder .*no new complete image after trigger 1"):
            cam.capture(timeout=0.2)


# -- OpenCV capture -----------------------------------------------------------------------
class ExternalTriggerDevice:
    """Stands in for a camera in external-trigger mode: grab() returns after each pulse."""

    def __init__(self) -> None:
        self.pulses = threading.Semaphore(0)
        self.count = 0
        self.open = True

    def isOpened(self) -> bool:
        return self.open

    def grab(self) -> bool:
        if self.open and self.pulses.acquire(timeout=0.05):   # 50 ms read timeout
            time.sleep(0.02)                                  # readout
            self.count += 1
            return True
        return False

    def retrieve(self):
        return True, _pattern(self.count)

    def release(self) -> None:
        self.open = False


def test_v4l2_source_returns_the_frame_after_the_trigger():
    dev = ExternalTriggerDevice()
    src = V4L2Source("ext", open_capture=lambda: dev)
    dev.pulses.release()                                   # a frame before the capture: stale
    time.sleep(0.1)
    with TriggerBoardEmulator(lambda c, t: dev.pulses.release()) as emu, \
            TriggeredCamera(TriggerBoard(emu.port), src, K) as cam:
        f = cam.capture(timeout=1.0)
    assert int(f.image[0, 0, 0]) == 2 and f.sequence == 1


def test_v4l2_source_on_ended_stream_is_capture_error(tmp_path):
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"f{i:03d}.png"), _pattern(i))
    src = V4L2Source(str(tmp_path / "f%03d.png"),
                     open_capture=lambda: cv2.VideoCapture(str(tmp_path / "f%03d.png"), cv2.CAP_IMAGES))
    time.sleep(0.2)                                        # the three frames are read and gone
    with TriggerBoardEmulator() as emu, TriggeredCamera(TriggerBoard(emu.port), src, K) as cam:
        with pytest.raises(CaptureError, match=r"no frame after trigger 1 before the deadline \(last device error: grab failed"):
            cam.capture(timeout=0.5)
