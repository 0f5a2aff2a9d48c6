"""The light's piecewise part (estimation/changes/light.py): a gloss that steps at a material's
edge is followed within the material, a change is not."""
import numpy as np
import pytest
import cv2

from acr.estimation.changes import ChangeConfig, detect_changes
from acr.estimation.changes.light import material_pieces, piecewise_median

from test_changes import AT_3, H, H_SHIFT, W, _shade, _texture, _warp

# A glossy panel (a window of another pigment) in a matte wall; in the reference a broad
# highlight whitens the whole panel (80 levels), under the current light it has none.
PANEL = (slice(100, 260), slice(160, 300))
# At the former fixed threshold, as the cue tests in test_changes.py (noiseless scenes); the
# materials are an option (off by default: README.md here).
MATERIALS = 24
PIECEWISE = ChangeConfig(**AT_3, chroma_materials=MATERIALS, chroma_material_window=3.0)
PLAIN = ChangeConfig(**AT_3, chroma_materials=0)


def _panel_scene():
    wall = _texture(4) * np.array([0.45, 0.6, 0.85], np.float32)
    grain = cv2.GaussianBlur(np.random.default_rng(9).standard_normal((H, W)).astype(np.float32), (0, 0), 1.0)
    alb = wall.copy()
    alb[PANEL] = np.array([0.22, 0.34, 0.5], np.float32) * (1 + 0.1 * grain[PANEL] / grain.std())[..., None]
    gloss = np.zeros((H, W), np.float32)
    gloss[PANEL] = 80.0
    return alb, gloss


def _glossy(img, gloss):
    return np.clip(img.astype(np.float32) + gloss[..., None], 0, 255).astype(np.uint8)


def test_median_within_a_material_follows_it_at_its_corner():
    """A quarter of the window is the material (its corner): the plain median takes the other
    material's value, the piecewise one the material's own."""
    labels = np.zeros((60, 60), np.float32)
    labels[30:, 30:] = 1.0
    q = np.where(labels > 0, 200, 50).astype(np.uint8)
    chroma = [labels, 1 - labels, np.zeros_like(labels)]
    pieces = material_pieces(chroma, 2, 15)
    both = (pieces, pieces)             # the material edge is in both images
    assert cv2.medianBlur(q, 15)[31, 31] == 50
    assert piecewise_median(q, 15, both, 15)[31, 31] == 200
    assert piecewise_median(q, 15, both, 15)[10, 10] == 50


def test_median_does_not_follow_a_material_of_one_image_only():
    """A compact blob that only the current image has (a change) is not followed."""
    q = np.full((60, 60), 50, np.uint8)
    q[25:33, 25:33] = 200
    blob = (q > 100).astype(np.float32)
    ref = material_pieces([np.zeros_like(blob), np.ones_like(blob), np.zeros_like(blob)], 2, 15)
    cur = material_pieces([blob, 1 - blob, np.zeros_like(blob)], 2, 15)
    assert piecewise_median(q, 15, (ref, cur), 15)[28, 28] == 50


def test_glossy_panel_corners_are_not_changes():
    """Without the materials the local balance takes the wall's correction at the panel's corners
    (a quarter of its window): 1 800 px of false alarms; within the materials, a fifth of it."""
    alb, gloss = _panel_scene()
    ref = _glossy(_shade(alb, 0.8, 0.0), gloss)
    cur = _warp(_shade(alb, 0.6, 0.2))
    plain = detect_changes(ref, cur, H_cur_ref=H_SHIFT, config=PLAIN).changed.sum()
    piecewise = detect_changes(ref, cur, H_cur_ref=H_SHIFT, config=PIECEWISE).changed.sum()
    assert plain > 1000
    assert piecewise * 3 < plain


@pytest.mark.parametrize("where", ["panel", "corner"])
def test_change_is_still_found(where):
    """A blue stain on the glossy panel (current image only), and the panel's corner repainted like the
    wall (a material of both images, but its own part of it changed)."""
    alb, gloss = _panel_scene()
    ref = _glossy(_shade(alb, 0.8, 0.0), gloss)
    changed = alb.copy()
    if where == "panel":
        box = (slice(170, 186), slice(220, 238))
        changed[box] = changed[box] * 0.35 + np.array([0.5, 0.3, 0.1], np.float32) * 0.65
    else:
        box = (slice(100, 124), slice(160, 184))
        changed[box] = alb[box[0], 100:124]
    res = detect_changes(ref, _warp(_shade(changed, 0.6, 0.2)), H_cur_ref=H_SHIFT, config=PIECEWISE)
    inside = np.zeros((H, W), bool)
    inside[box] = True
    inside = cv2.warpPerspective(inside.astype(np.uint8), H_SHIFT, (W, H), flags=cv2.INTER_NEAREST) > 0
    assert (res.changed & inside).sum() > 0.5 * inside.sum()
