import numpy as np
from PIL import Image

from floorloc_trainer.preprocess import decode_pose, letterbox_geometry, preprocess

MEAN, STD = (0.5, 0.5, 0.5), (0.25, 0.25, 0.25)


def test_letterbox_keeps_aspect_and_pads_top_left():
    img = np.full((50, 100, 3), 255, np.uint8)
    x, geo = preprocess(img, 64, MEAN, STD)
    assert (geo.width, geo.height) == (64, 32) and abs(geo.scale - 0.64) < 1e-9
    assert x.shape == (3, 64, 64)
    assert np.allclose(x[:, :32, :], 2.0)  # (1 - 0.5) / 0.25
    assert np.all(x[:, 32:, :] == 0.0)  # padding after normalisation


def test_alpha_is_composited_over_white_and_grey_expanded():
    rgba = Image.new("RGBA", (10, 10), (0, 0, 0, 0))
    x, _ = preprocess(rgba, 10, MEAN, STD)
    assert np.allclose(x, 2.0)
    grey = Image.new("L", (10, 10), 0)
    x, _ = preprocess(grey, 10, MEAN, STD)
    assert np.allclose(x, -2.0)


def test_decode_pose_maps_the_peak_cell_centre_back_to_original_pixels():
    geo = letterbox_geometry(400, 200, 100)  # scale 0.25
    heat = np.zeros((1, 100, 100), np.float32)
    heat[0, 10, 20] = 5.0
    heat[0, 80, 80] = 9.0  # in the padding (resized height is 50): ignored
    pose = decode_pose(heat, np.array([0.0, 1.0]), geo)
    assert abs(pose["x_px"] - 20.5 / 0.25) < 1e-6 and abs(pose["y_px"] - 10.5 / 0.25) < 1e-6
    assert abs(pose["yaw_deg"] - 90.0) < 1e-6
