"""The self-contained 3D HTML viewer: its data round-trips, it fetches nothing, it renders in a real headless
browser (screenshot non-blank, box edges drawn in their colours), and scripts/demo.py writes one page per frame
with the ground truth of a KITTI-layout folder."""
import base64
import os
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

sys.path.insert(0, os.path.dirname(__file__))
import engine_tiny_plugin  # noqa: E402
from engine_subprocess import run_inprocess  # noqa: E402
from easydict import EasyDict  # noqa: E402

from pcdet_trail.config import cfg_from_yaml_file  # noqa: E402
from pcdet_trail.engine.demo import DemoDataset, load_kitti_gt  # noqa: E402
from pcdet_trail.engine.viewer3d import GT_COLOR, PRED_COLORS, POINT_SCALE, save_viewer_html, viewer_html  # noqa: E402
from pcdet_trail.models import build_network  # noqa: E402
from pcdet_trail.utils.checkpoint import checkpoint_state, save_checkpoint  # noqa: E402

BROWSERS = ("chromium", "chromium-headless-shell", "chromium-browser", "google-chrome", "chrome")


def _scene():
    rng = np.random.default_rng(0)
    ground = np.stack([rng.uniform(0, 50, 8000), rng.uniform(-25, 25, 8000), rng.normal(-1.7, 0.03, 8000)], 1)
    car = np.stack([rng.uniform(18, 22, 1500), rng.uniform(-0.9, 0.9, 1500), rng.uniform(-1.7, -0.2, 1500)], 1)
    points = np.concatenate([ground, car]).astype(np.float32)  # (9500, 3)
    gt = np.array([[20.0, 0.0, -0.95, 4.0, 1.8, 1.5, 0.2]], dtype=np.float32)
    pred = np.array([[20.3, 0.2, -0.95, 3.9, 1.7, 1.5, 0.25], [30.0, 8.0, -0.9, 0.8, 0.6, 1.7, 0.0]], dtype=np.float32)
    return points, gt, pred


def _payload(page: str) -> str:
    return re.search(r"const DATA = (\{.*?\});\n", page, re.S).group(1)


def test_page_is_self_contained_and_carries_the_data():
    points, gt, pred = _scene()
    page = viewer_html(points, gt, pred, pred_labels=[1, 2], pred_scores=[0.91, 0.42],
                       class_names=["Car", "Pedestrian"], title="frame <0>")
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", page)  # no CDN, nothing fetched
    assert "import(" not in page and "fetch(" not in page and "<title>frame &lt;0&gt;</title>" in page
    import json
    data = json.loads(_payload(page))
    decoded = np.frombuffer(base64.b64decode(data["points"]), dtype="<i2").reshape(-1, 3) / POINT_SCALE
    np.testing.assert_allclose(decoded, points, atol=0.5 / POINT_SCALE + 1e-6)
    assert [b["text"] for b in data["boxes"]] == ["Car", "Car 0.91", "Pedestrian 0.42"]
    assert [b["color"] for b in data["boxes"]] == [GT_COLOR, PRED_COLORS[0], PRED_COLORS[1]]
    corners = np.array(data["boxes"][0]["c"])  # (8, 3): OpenPCDet's corner order, bottom face first
    np.testing.assert_allclose(corners.mean(0), gt[0, :3], atol=1e-3)
    assert corners[:4, 2].max() < corners[4:, 2].min()
    many = np.random.default_rng(1).uniform(-10, 10, (5000, 4))
    thin = json.loads(_payload(viewer_html(many, max_points=1000)))
    assert len(base64.b64decode(thin["points"])) == 1000 * 3 * 2 and thin["boxes"] == []


def _browser():
    for name in BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    return None


def _screenshot(browser, page_path, png_path, view=""):
    cmd = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
           f"--screenshot={png_path}", "--window-size=800,600", page_path.as_uri() + view]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and png_path.is_file(), proc.stderr[-2000:]
    import matplotlib.image

    return (matplotlib.image.imread(str(png_path))[..., :3] * 255).round().astype(np.int64)  # (H, W, 3)


def _count(image, hex_color, tol=12):
    rgb = np.array([int(hex_color[i:i + 2], 16) for i in (1, 3, 5)])
    return int((np.abs(image - rgb).max(axis=-1) <= tol).sum())


@pytest.mark.skipif(_browser() is None, reason="no chromium binary (apt-get install chromium-headless-shell, or "
                                               "scripts/setup_env.sh --test as root)")
def test_page_renders_points_and_boxes_in_headless_chromium(tmp_path):
    points, gt, pred = _scene()
    browser = _browser()
    with_boxes = _screenshot(browser, save_viewer_html(tmp_path / "boxes.html", points, gt, pred, [1, 2], [0.9, 0.6],
                                                       ["Car", "Pedestrian"]), tmp_path / "boxes.png")
    no_boxes = _screenshot(browser, save_viewer_html(tmp_path / "plain.html", points, class_names=["Car", "Pedestrian"]),
                           tmp_path / "plain.png")
    assert with_boxes.shape == (600, 800, 3)
    assert with_boxes.std() > 10 and len(np.unique(with_boxes.reshape(-1, 3), axis=0)) > 50  # not blank
    # the legend shows each colour in both pages; the box edges add many more pixels of it
    for color in (GT_COLOR, PRED_COLORS[0], PRED_COLORS[1]):
        assert _count(with_boxes, color) > _count(no_boxes, color) + 40, color
    scene = no_boxes[80:570]  # below the control bar, above the help line: only points are drawn there
    assert scene.size // 3 - _count(scene, "#111111", tol=2) > 3000  # points drawn
    # the camera moves: a top-down start view from the address draws a different picture, boxes included
    top = _screenshot(browser, tmp_path / "boxes.html", tmp_path / "top.png", view="#pitch=1.55&dist=30")
    assert np.abs(top[80:570] - with_boxes[80:570]).max(axis=-1).mean() > 5
    assert _count(top, GT_COLOR) > _count(no_boxes, GT_COLOR) + 40


def _kitti_folder(tmp_path, cfg):
    """training/{velodyne,label_2,calib} with one frame: the tiny plugin's points and one Car label."""
    split = tmp_path / "kitti" / "training"
    for sub in ("velodyne", "label_2", "calib"):
        (split / sub).mkdir(parents=True)
    points, _, _ = engine_tiny_plugin._frame(0, cfg.DATA_CONFIG.POINT_CLOUD_RANGE)
    points.tofile(split / "velodyne" / "000000.bin")
    rot = "0 -1 0 0 0 0 -1 0 1 0 0 0"  # LiDAR (x, y, z) -> camera (-y, -z, x), no offset
    p = "700 0 600 0 0 700 180 0 0 0 1 0"
    (split / "calib" / "000000.txt").write_text(
        f"P0: {p}\nP1: {p}\nP2: {p}\nP3: {p}\nR0_rect: 1 0 0 0 1 0 0 0 1\nTr_velo_to_cam: {rot}\n"
        "Tr_imu_to_velo: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    # a car at LiDAR (10, 2) with its bottom at z = -1, heading 0 (camera ry = -pi/2), and a DontCare row
    (split / "label_2" / "000000.txt").write_text(
        "Car 0.00 0 0.00 100 100 200 200 1.56 1.60 3.90 -2.00 1.00 10.00 -1.5707963\n"
        "DontCare -1 -1 -10 0 0 10 10 -1 -1 -1 -1000 -1000 -1000 -10\n")
    return split / "velodyne"


def test_demo_writes_png_and_html_per_frame_with_kitti_ground_truth(tmp_path):
    cfg_file = engine_tiny_plugin.write_tiny_cfg(tmp_path)
    cfg = cfg_from_yaml_file(cfg_file, EasyDict())
    velodyne = _kitti_folder(tmp_path, cfg)
    boxes, labels = load_kitti_gt(velodyne / "000000.bin", cfg.CLASS_NAMES)
    np.testing.assert_allclose(boxes, [[10.0, 2.0, -1.0 + 0.78, 3.9, 1.6, 1.56, 0.0]], atol=1e-5)
    assert labels.tolist() == [cfg.CLASS_NAMES.index("Car") + 1]
    assert load_kitti_gt(tmp_path / "elsewhere.bin", cfg.CLASS_NAMES) is None
    dataset = DemoDataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, root_path=velodyne, ext=".bin")
    torch.manual_seed(0)
    ckpt = save_checkpoint(checkpoint_state(build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)),
                           tmp_path / "model")
    out = tmp_path / "vis"
    assert run_inprocess("demo.py", "--cfg_file", cfg_file, "--data_path", velodyne, "--ckpt", ckpt,
                         "--out_dir", out, "--score_thresh", "0.0") == 0
    assert sorted(p.name for p in out.iterdir()) == ["demo_000000.html", "demo_000000.png"]
    import json
    data = json.loads(_payload((out / "demo_000000.html").read_text()))
    gt_boxes = [b for b in data["boxes"] if b["gt"]]
    assert len(gt_boxes) == 1 and gt_boxes[0]["text"] == "Car"
    np.testing.assert_allclose(np.array(gt_boxes[0]["c"]).mean(0), [10.0, 2.0, -0.22], atol=1e-3)
    assert len([b for b in data["boxes"] if not b["gt"]]) > 0 and data["points"]
