"""Camera backends without camera hardware: V4L2 controls on OpenCV's own capture of a video
file and on a scripted device; the DSLR (libgphoto2) and GenICam (harvesters) sources against
the real bindings up to the missing device, and against scripted stand-ins of exactly the calls
they make (drivers/camera_dslr.py, drivers/camera_genicam.py list them) for the rest."""
from __future__ import annotations

import time
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from acr.drivers.camera_dslr import GPhoto2Source
from acr.drivers.camera_genicam import GenICamSource
from acr.drivers.camera_settings import apply_capture_properties
from acr.drivers.errors import CaptureError, DriverConfigError, NotSupportedError
from acr.daemon.composition import check_rig
from acr.drivers.trigger import TriggerResult

TRIG = TriggerResult(1, 0.0, 0.0)


def _image(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (48, 64, 3), dtype=np.uint8)


# --------------------------------------------------------------------------- V4L2 controls
def test_v4l2_controls_refused_by_a_video_file(tmp_path):
    """OpenCV's file backend has no camera controls: every one is reported refused, none applied."""
    path = str(tmp_path / "clip.avi")
    w = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 5, (64, 48))
    assert w.isOpened()
    for i in range(3):
        w.write(_image(i))
    w.release()
    cap = cv2.VideoCapture(path)
    assert cap.isOpened()
    rep = apply_capture_properties(cap, {"exposure": 100, "gain": 4, "white_balance_k": 5000, "focus": 30})
    cap.release()
    assert rep.applied == {} and set(rep.refused) == {"exposure", "gain", "white_balance_k", "focus"}


class ScriptedV4L2:
    """A device with manual exposure (steps of 1), gain clamped at 10, no focus control."""

    def __init__(self):
        self.props = {cv2.CAP_PROP_AUTO_EXPOSURE: 3.0, cv2.CAP_PROP_EXPOSURE: 156.0, cv2.CAP_PROP_GAIN: 0.0,
                      cv2.CAP_PROP_AUTO_WB: 1.0, cv2.CAP_PROP_WB_TEMPERATURE: 4600.0}

    def set(self, prop, value):
        if prop not in self.props:
            return False
        self.props[prop] = min(value, 10.0) if prop == cv2.CAP_PROP_GAIN else float(round(value))
        return True

    def get(self, prop):
        return self.props.get(prop, -1.0)


def test_v4l2_controls_set_read_back_and_refusals():
    dev = ScriptedV4L2()
    rep = apply_capture_properties(dev, {"exposure": 80.2, "gain": 24, "white_balance_k": 5200, "focus": 0})
    assert rep.applied == {"exposure": 80.0, "white_balance_k": 5200.0}
    assert dev.props[cv2.CAP_PROP_AUTO_EXPOSURE] == 1.0 and dev.props[cv2.CAP_PROP_AUTO_WB] == 0.0   # manual first
    assert rep.refused["gain"] == "asked 24, the device reads back 10"
    assert "no manual mode" in rep.refused["focus"]


def test_camera_sources_in_config_check(tmp_path):
    chain = {"axes": [{"name": "x", "type": "linear", "axis": [1, 0, 0], "limits_mm": [-10, 10]}]}
    axes = {"x": {"driver": "twin", "kind": "linear", "travel_min_mm": -10, "travel_max_mm": 10,
                  "speed_mm_s": 5, "accel_mm_s2": 10}}
    (tmp_path / "K.json").write_text('{"K": [[100, 0, 32], [0, 100, 24], [0, 0, 1]], "width": 64, "height": 48}')
    (tmp_path / "vendor.cti").write_text("")
    trigger = {"port": "/dev/ttyACM9"}
    for cam in ({"source": "v4l2", "device": 0, "exposure": 120, "focus": 0},
                {"source": "gphoto2", "port": "usb:001,004", "settings": {"iso": "100", "shutterspeed": "1/125"}},
                {"source": "genicam", "cti": "vendor.cti", "features": {"ExposureTime": 8000.0}}):
        check_rig({"type": "hardware", "chain": chain, "axes": axes, "trigger": trigger,
                   "camera": {"intrinsics": "K.json", **cam}}, base_dir=tmp_path)
    with pytest.raises(DriverConfigError, match=r"\[rig.camera.settings\] option .iso."):
        check_rig({"type": "hardware", "chain": chain, "axes": axes, "trigger": trigger,
                   "camera": {"intrinsics": "K.json", "source": "gphoto2", "settings": {"iso": [100]}}},
                  base_dir=tmp_path)
    with pytest.raises(DriverConfigError, match="exposur"):
        check_rig({"type": "hardware", "chain": chain, "axes": axes, "trigger": trigger,
                   "camera": {"intrinsics": "K.json", "source": "v4l2", "exposur": 1}}, base_dir=tmp_path)


# --------------------------------------------------------------------------- libgphoto2
def test_gphoto2_binding_without_a_camera():
    gp = pytest.importorskip("gphoto2", reason="extra 'dslr' not installed (pip install 'acr[dslr]')")
    abilities = gp.CameraAbilitiesList()
    abilities.load()
    assert abilities.count() > 1000                  # the camera models libgphoto2 knows
    with pytest.raises(CaptureError, match=r"libgphoto2 finds no usable camera \(\[-105\] Unknown model\)"):
        GPhoto2Source()


class _GPError(Exception):
    pass


class _Widget:
    def __init__(self, value, choices=(), readonly=False):
        self.value, self.choices, self.readonly = value, list(choices), readonly

    def get_value(self):
        return self.value

    def set_value(self, v):
        self.value = v

    def get_choices(self):
        return iter(self.choices)

    def get_readonly(self):
        return self.readonly

    def get_type(self):
        return FakeGP.GP_WIDGET_RADIO if self.choices else FakeGP.GP_WIDGET_TEXT


class _Config:
    def __init__(self, widgets):
        self.widgets = widgets

    def get_child_by_name(self, name):
        if name not in self.widgets:
            raise _GPError(f"[-2] Bad parameters: {name}")
        return self.widgets[name]


class FakeGP:
    """The calls GPhoto2Source makes, scripted: a camera in M mode whose ISO 50 is accepted by
    the menu but kept at 100 by the body, and an event queue played by the test."""

    GPhoto2Error = _GPError
    GP_EVENT_TIMEOUT, GP_EVENT_FILE_ADDED = 1, 2
    GP_WIDGET_TEXT, GP_WIDGET_RADIO, GP_WIDGET_MENU = 2, 5, 6
    GP_FILE_TYPE_NORMAL = 1

    def __init__(self):
        self.cam = SimpleNamespace(files={}, events=[], deleted=[], exited=False, widgets={
            "iso": _Widget("400", ["100", "200", "400", "50"]),
            "shutterspeed": _Widget("1/60", ["1/60", "1/125", "1/250"]),
            "aperture": _Widget("8", ["4", "5.6", "8"], readonly=True),
            "imageformat": _Widget("Large Fine JPEG", ["Large Fine JPEG", "RAW + Large Fine JPEG"]),
        })

    def Camera(self):
        fake = self.cam

        class Camera:
            def init(self):
                pass

            def get_config(self):
                return _Config(fake.widgets)

            def set_config(self, config):
                if fake.widgets["iso"].value == "50":             # the body keeps its lowest native ISO
                    fake.widgets["iso"].value = "100"

            def wait_for_event(self, timeout_ms):
                if fake.events:
                    return fake.events.pop(0)
                time.sleep(timeout_ms / 1000.0)
                return FakeGP.GP_EVENT_TIMEOUT, None

            def file_get(self, folder, name, kind):
                data = fake.files[(folder, name)]
                return SimpleNamespace(get_data_and_size=lambda: data)

            def file_delete(self, folder, name):
                fake.deleted.append(name)

            def exit(self):
                fake.exited = True

        return Camera()

    def add_file(self, name, image):
        ok, png = cv2.imencode(".png", image)
        self.cam.files[("/store_00010001/DCIM/100CANON", name)] = png.tobytes()
        self.cam.events.append((self.GP_EVENT_FILE_ADDED,
                                SimpleNamespace(folder="/store_00010001/DCIM/100CANON", name=name)))


def test_gphoto2_source_settings_download_and_events():
    gp = FakeGP()
    src = GPhoto2Source(settings={"iso": "50", "shutterspeed": "1/125", "aperture": "4", "whitebalance": "Daylight",
                                  "imageformat": "RAW"}, gp=gp)
    assert src.settings.applied == {"shutterspeed": "1/125"}
    assert src.settings.refused["iso"] == "asked '50', the camera reads back '100'"
    assert "read-only" in src.settings.refused["aperture"]
    assert src.settings.refused["whitebalance"] == "this camera has no such setting"
    assert src.settings.refused["imageformat"].startswith("'RAW' is not offered (choices: Large Fine JPEG")
    # a file announced before the trigger is dropped (and deleted), the one after it is returned
    stale, fresh = _image(1), _image(2)
    gp.add_file("IMG_0001.JPG", stale)
    src.arm()
    gp.add_file("IMG_0002.JPG", fresh)
    got = src.wait_frame(None, TRIG, time.monotonic() + 2.0)
    assert np.array_equal(got, fresh) and gp.cam.deleted == ["IMG_0001.JPG", "IMG_0002.JPG"]
    t0 = time.monotonic()
    with pytest.raises(CaptureError, match="no file from the camera after trigger 1"):
        src.wait_frame(None, TRIG, time.monotonic() + 0.3)
    assert 0.25 < time.monotonic() - t0 < 1.0
    src.shutdown()
    assert gp.cam.exited


# --------------------------------------------------------------------------- harvesters
def test_harvesters_without_a_producer(tmp_path):
    core = pytest.importorskip("harvesters.core", reason="extra 'genicam' not installed (pip install 'acr[genicam]')")
    with pytest.raises(CaptureError, match="GenTL producer .* not found"):
        GenICamSource(tmp_path / "none.cti")
    h = core.Harvester()                      # the library itself, with no producer: no device
    h.update()
    assert len(h.device_info_list) == 0
    h.reset()


class _Node:
    def __init__(self, value, clamp=None, readonly=False):
        self._v, self.clamp, self.readonly = value, clamp, readonly

    @property
    def value(self):
        return self._v

    @value.setter
    def value(self, v):
        if self.readonly:
            raise PermissionError("AccessException: node is not writable")
        self._v = min(v, self.clamp) if self.clamp is not None else v


class FakeHarvester:
    """The calls GenICamSource makes, scripted: one camera, buffers played by the test."""

    last = None

    def __init__(self):
        FakeHarvester.last = self
        self.files, self.buffers, self.requeued, self.log = [], [], 0, []
        self.nodes = SimpleNamespace(TriggerSelector=_Node("FrameStart"), TriggerMode=_Node("Off"),
                                     TriggerSource=_Node("Software"), ExposureTime=_Node(10000.0, clamp=30000.0),
                                     Gain=_Node(0.0, readonly=True))
        self.device_info_list = []

    def add_file(self, path):
        self.files.append(path)

    def update(self):
        self.device_info_list = [SimpleNamespace(serial_number="A123")]

    def create(self, key):
        outer = self

        class IA:
            remote_device = SimpleNamespace(node_map=outer.nodes)

            def start(self):
                outer.log.append("start")

            def try_fetch(self, timeout):
                if outer.buffers:
                    return outer.buffers.pop(0)
                time.sleep(timeout)
                return None

            def stop(self):
                outer.log.append("stop")

            def destroy(self):
                outer.log.append("destroy")

        outer.log.append(("create", key))
        return IA()

    def reset(self):
        self.log.append("reset")

    def push(self, image):
        h, w = image.shape[:2]
        comp = SimpleNamespace(data=image.reshape(-1), width=w, height=h, num_components_per_pixel=1,
                               data_format="Mono8")

        def queue():
            self.requeued += 1
        self.buffers.append(SimpleNamespace(payload=SimpleNamespace(components=[comp]), queue=queue))


def test_genicam_source_trigger_features_and_frames(tmp_path):
    cti = tmp_path / "vendor.cti"
    cti.write_text("")
    src = GenICamSource(cti, serial_number="A123", features={"ExposureTime": 50000.0, "Gain": 6.0, "Gamma": 1.0},
                        harvester_cls=FakeHarvester)
    h = FakeHarvester.last
    assert h.files == [str(cti)] and ("create", {"serial_number": "A123"}) in h.log and "start" in h.log
    assert src.settings.applied["TriggerMode"] == "On" and src.settings.applied["TriggerSource"] == "Line1"
    assert src.settings.refused["ExposureTime"] == "asked 50000.0, the camera reads back 30000.0"
    assert "not writable" in src.settings.refused["Gain"] and src.settings.refused["Gamma"] == "this camera has no such feature"
    stale, fresh = _image(3)[..., 0].copy(), _image(4)[..., 0].copy()
    h.push(stale)
    src.arm()
    h.push(fresh)
    got = src.wait_frame(None, TRIG, time.monotonic() + 2.0)
    assert np.array_equal(got, fresh) and h.requeued == 2            # both buffers back to the stream
    with pytest.raises(CaptureError, match="no frame after trigger 1"):
        src.wait_frame(None, TRIG, time.monotonic() + 0.3)
    src.shutdown()
    assert h.log[-3:] == ["stop", "destroy", "reset"]


def test_genicam_refuses_without_hardware_trigger(tmp_path):
    cti = tmp_path / "vendor.cti"
    cti.write_text("")

    class NoTrigger(FakeHarvester):
        def __init__(self):
            super().__init__()
            self.nodes.TriggerMode = _Node("Off", readonly=True)

    with pytest.raises(CaptureError, match="cannot use hardware trigger: TriggerMode"):
        GenICamSource(cti, harvester_cls=NoTrigger)
    assert FakeHarvester.last.log[-1] == "reset"                      # released on the way out


def test_genicam_source_brackets_its_exposure(tmp_path):
    """A shorter exposure for one trigger (daemon/inspection.py's bracket), read back, restored;
    a camera without ExposureTime says so."""
    cti = tmp_path / "vendor.cti"
    cti.write_text("")
    src = GenICamSource(cti, features={"ExposureTime": 20000.0}, harvester_cls=FakeHarvester)
    nodes = FakeHarvester.last.nodes
    assert src.set_exposure_scale(0.25) == pytest.approx(0.25) and nodes.ExposureTime.value == 5000.0
    assert src.set_exposure_scale(1.0) == 1.0 and nodes.ExposureTime.value == 20000.0
    with pytest.raises(NotSupportedError, match="reads back 30000"):   # clamped: refused, not taken as asked
        src.set_exposure_scale(4.0)
    src.shutdown()

    class NoExposure(FakeHarvester):
        def __init__(self):
            super().__init__()
            del self.nodes.ExposureTime

    src = GenICamSource(cti, harvester_cls=NoExposure)
    with pytest.raises(NotSupportedError, match="no ExposureTime"):
        src.set_exposure_scale(0.25)
    src.shutdown()
