"""What made `acr estimate changes` fast stays, and changes no result: the heap keeps freed
memory, registration does not depend on where its arrays lie, the start reads no package
metadata, the outputs are written side by side with every write error still one line."""
import subprocess
import sys

import cv2
import numpy as np
import pytest

from acr.daemon.cli import EXIT_USER_ERROR, main
from acr.estimation.changes.register import gradient_representation
from test_changes import _changed, _shade, _texture, _warp

_HEAP_PROBE = """
import resource, sys
from concurrent.futures import ThreadPoolExecutor
import numpy as np
if sys.argv[1] == "on":
    from acr.daemon.commands.heap import keep_freed_memory
    assert keep_freed_memory()
def work(_):
    a = np.ones((1280, 1920), np.float32); b = a * 2; c = b + a   # three image-sized arrays, then freed
    return float(c[0, 0])
def rounds():
    work(0)
    with ThreadPoolExecutor(2) as pool:
        list(pool.map(work, range(2)))
rounds()
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    rounds()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_image_arrays_are_reused_without_page_faults():
    def faults(mode: str) -> int:
        out = subprocess.run([sys.executable, "-c", _HEAP_PROBE, mode], capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        return int(out.stdout)

    off, on = faults("off"), faults("on")
    # 10 rounds x 9 arrays x 2400 pages fault again with glibc's defaults (measured ~16k); kept, a few hundred
    assert off > 5000 and on < off / 5, (off, on)


def _at_offset(img: np.ndarray, offset: int) -> np.ndarray:
    """A copy of ``img`` starting ``offset`` bytes after a 64-byte boundary."""
    buf = np.empty(img.nbytes + 128, np.uint8)
    start = (-buf.ctypes.data) % 64 + offset
    out = buf[start:start + img.nbytes].view(img.dtype).reshape(img.shape)
    out[...] = img
    return out


@pytest.fixture(scope="module")
def pair():
    alb = _texture(1)
    return _shade(alb, 0.8, 0.0), _warp(_shade(_changed(alb), 0.6, 0.25))


def test_the_gradient_representation_does_not_depend_on_memory_alignment(pair):
    grey = cv2.cvtColor(pair[1], cv2.COLOR_BGR2GRAY).astype(np.float32)
    reps = [gradient_representation(_at_offset(grey, k), 1.0) for k in (0, 16, 32, 48, 8)]
    assert all(np.array_equal(r, reps[0]) for r in reps[1:])


def test_start_up_reads_no_package_metadata():
    code = ("import sys\nfrom acr.daemon.cli import build_parser\nbuild_parser('estimate')\n"
            "print('importlib.metadata' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "False", out.stderr


@pytest.fixture()
def files(tmp_path, pair):
    cv2.imwrite(str(tmp_path / "ref.png"), pair[0])
    cv2.imwrite(str(tmp_path / "cur.png"), pair[1])
    return tmp_path


@pytest.mark.parametrize("blocked", ["change_map.png", "change_prob.png", "regions.json"])
def test_an_output_that_cannot_be_written_is_one_line_and_the_others_are_written(files, capsys, blocked):
    out = files / "out"
    (out / blocked).mkdir(parents=True)                   # a folder where the file should go
    code = main(["estimate", "changes", "--ref", str(files / "ref.png"), "--cur", str(files / "cur.png"),
                 "--out", str(out)])
    err = capsys.readouterr().err
    assert code == EXIT_USER_ERROR and err.count("\n") == 1 and blocked in err and "cannot write" in err
    written = {"change_map.png", "change_prob.png", "regions.json"} - {blocked}
    assert all((out / f).is_file() and (out / f).stat().st_size > 0 for f in written)


def test_both_images_missing_names_the_reference_first(files, capsys):
    code = main(["estimate", "changes", "--ref", str(files / "no_ref.png"), "--cur", str(files / "no_cur.png"),
                 "--out", str(files / "out")])
    err = capsys.readouterr().err
    assert code == EXIT_USER_ERROR and "ref image" in err and "no_cur" not in err
