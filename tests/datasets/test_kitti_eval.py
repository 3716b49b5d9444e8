"""KITTI official evaluation: hand-computed cases for matching, difficulty rules, PR sampling, R11 / R40, AOS.

Most cases use 80 easy cars (20 frames x 4). With 80 valid GT the devkit's `get_thresholds` keeps the TP
scores of ranks 0, 1, 3, 5, ..., 79 (41 thresholds; threshold k >= 1 sits at recall k / 40), so curve point
k of a perfect ranking has precision 1 at every k and both R11 and R40 are 100.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from pcdet_trail.datasets.kitti.kitti_object_eval_python import eval as kitti_eval
from pcdet_trail.datasets.kitti.kitti_object_eval_python.rotate_iou import rotate_iou_cpu_eval

torch.set_num_threads(1)

SLOT_X = (-9.0, -3.0, 3.0, 9.0)  # 4 m long cars along camera x, 2 m apart


def obj(name="Car", bbox=(0, 100, 100, 150), loc=(0.0, 1.65, 20.0), dims=(4.0, 1.5, 1.6), ry=0.0, alpha=None,
        truncated=0.0, occluded=0, score=1.0):
    return dict(name=name, bbox=bbox, loc=loc, dims=dims, ry=ry, alpha=ry if alpha is None else alpha,
                truncated=truncated, occluded=occluded, score=score)


def anno(objs):
    """KITTI anno dict (camera frame) from a list of `obj` dicts."""
    return {
        "name": np.array([o["name"] for o in objs], dtype=str),
        "truncated": np.array([o["truncated"] for o in objs], dtype=np.float64),
        "occluded": np.array([o["occluded"] for o in objs], dtype=np.float64),
        "alpha": np.array([o["alpha"] for o in objs], dtype=np.float64),
        "bbox": np.array([o["bbox"] for o in objs], dtype=np.float64).reshape(-1, 4),
        "dimensions": np.array([o["dims"] for o in objs], dtype=np.float64).reshape(-1, 3),
        "location": np.array([o["loc"] for o in objs], dtype=np.float64).reshape(-1, 3),
        "rotation_y": np.array([o["ry"] for o in objs], dtype=np.float64),
        "score": np.array([o["score"] for o in objs], dtype=np.float64),
    }


def slot_obj(slot, **kw):
    """Object in one of 4 non-overlapping slots (distinct 3D places and 2D boxes)."""
    x1 = 50 + 300 * slot
    kw.setdefault("bbox", (x1, 100, x1 + 100, 150))
    kw.setdefault("loc", (SLOT_X[slot], 1.65, 20.0))
    return obj(**kw)


def eighty_cars(det_kw=None):
    """(gt, dt) frame lists: 20 frames x 4 easy cars, each detected exactly; det of rank r has score 1 - 0.01 r."""
    gt, dt = [], []
    for f in range(20):
        gt.append([slot_obj(s) for s in range(4)])
        dt.append([slot_obj(s, score=1.0 - 0.01 * (4 * f + s), **(det_kw(4 * f + s) if det_kw else {}))
                   for s in range(4)])
    return gt, dt


def evaluate(gt, dt, classes=("Car",)):
    """do_eval on frame lists -> dict of (num_class, 3 difficulties, 2 overlap sets) AP arrays."""
    gt_annos, dt_annos = [anno(g) for g in gt], [anno(d) for d in dt]
    idx = [list(kitti_eval.CLASS_TO_NAME.values()).index(c) for c in classes]
    min_overlaps = kitti_eval.official_min_overlaps()[:, :, idx]
    compute_aos = kitti_eval._aos_available(dt_annos)
    names = ("bbox", "bev", "3d", "aos", "bbox_R40", "bev_R40", "3d_R40", "aos_R40")
    return dict(zip(names, kitti_eval.do_eval(gt_annos, dt_annos, idx, min_overlaps, compute_aos)))


def fp_frames(num, score_of, box_kw=None, gt_objs=None):
    """`num` frames, each with one car detection of score score_of(j) and the given GT objects (default none)."""
    gt = [list(gt_objs(j)) if gt_objs else [] for j in range(num)]
    dt = [[slot_obj(0, score=score_of(j), **(box_kw or {}))] for j in range(num)]
    return gt, dt


GAP_SCORE = (lambda j: 0.6095 - 0.0002 * j)  # between TP ranks 39 (0.61) and 40 (0.60)
# 40 FPs between TP ranks 39 and 40: curve points k <= 20 (<= 40 TPs) keep precision 1, points k >= 21 see
# 2k TPs and 40 FPs; the right-max envelope is 80 / 120 = 2/3 there. R11: points 0, 4, ..., 20 -> 1 and
# 24, ..., 40 -> 2/3; R40: points 1..20 -> 1 and 21..40 -> 2/3.
R11_WITH_GAP_FPS = (6 * 1.0 + 5 * 2.0 / 3.0) / 11 * 100
R40_WITH_GAP_FPS = (20 * 1.0 + 20 * 2.0 / 3.0) / 40 * 100


def test_get_thresholds_samples_recall_points():
    scores = 1.0 - 0.01 * np.arange(80)
    thresholds = kitti_eval.get_thresholds(scores[::-1].copy(), 80)  # input order does not matter
    np.testing.assert_allclose(thresholds, scores[[0] + list(range(1, 80, 2))])
    # few GT: every TP score is a threshold; no GT: none
    np.testing.assert_allclose(kitti_eval.get_thresholds(np.array([0.7, 0.9]), 3), [0.9, 0.7])
    assert kitti_eval.get_thresholds(np.zeros(0), 0).shape == (0,)
    # 80 TPs of 160 GT: ranks 0, 3, 7, ..., 79 (recall up to 1/2) -> 21 thresholds
    np.testing.assert_allclose(kitti_eval.get_thresholds(scores, 160), scores[[0] + list(range(3, 80, 4))])


def test_perfect_detection_gives_100():
    gt, dt = eighty_cars()
    result, ret = kitti_eval.get_official_eval_result([anno(g) for g in gt], [anno(d) for d in dt], ["Car"])
    assert set(ret) == {f"Car_{m}/{d}_R40" for m in ("aos", "3d", "bev", "image") for d in ("easy", "moderate", "hard")}
    for value in ret.values():
        assert value == pytest.approx(100.0, abs=1e-9)
    assert "bbox AP:100.0000, 100.0000, 100.0000" in result
    assert "aos  AP:100.00, 100.00, 100.00" in result


def test_r11_and_r40_differ_as_defined():
    gt, dt = eighty_cars()
    fgt, fdt = fp_frames(40, GAP_SCORE)
    ap = evaluate(gt + fgt, dt + fdt)
    for metric in ("bbox", "bev", "3d"):
        np.testing.assert_allclose(ap[metric][0, :, 0], R11_WITH_GAP_FPS, atol=1e-9)
        np.testing.assert_allclose(ap[metric + "_R40"][0, :, 0], R40_WITH_GAP_FPS, atol=1e-9)
    assert R11_WITH_GAP_FPS == pytest.approx(84.848485, abs=1e-6)
    assert R40_WITH_GAP_FPS == pytest.approx(83.333333, abs=1e-6)


def test_shifted_box_flips_ap_across_iou_threshold():
    # 2D: shift by d px of a 100 px wide box -> IoU (100 - d) / (100 + d): 17 -> 0.709 > 0.7, 18 -> 0.695
    gt_box = np.array([[0.0, 100.0, 100.0, 150.0]])
    for d, iou in ((17, 83 / 117), (18, 82 / 118)):
        assert kitti_eval.image_box_overlap(gt_box + [d, 0, d, 0], gt_box)[0, 0] == pytest.approx(iou)
    # 3D / BEV: shift along x by s of a 4 m long box -> IoU (4 - s) / (4 + s): 0.70 -> 0.702, 0.72 -> 0.695
    for shift_px, shift_m, expect in ((17, 0.70, 100.0), (18, 0.72, 0.0)):
        gt, dt = eighty_cars(lambda r: {"bbox": (50 + 300 * (r % 4) + shift_px, 100, 150 + 300 * (r % 4) + shift_px,
                                                 150), "loc": (SLOT_X[r % 4] + shift_m, 1.65, 20.0)})
        ap = evaluate(gt, dt)
        for metric in ("bbox", "bev", "3d", "bbox_R40", "bev_R40", "3d_R40"):
            np.testing.assert_allclose(ap[metric][0, :, 0], expect, atol=1e-9)  # strict set: 0.7
        np.testing.assert_allclose(ap["3d_R40"][0, :, 1], 100.0, atol=1e-9)  # loose set: 3d at 0.5
    loc = np.array([[0.0, 1.65, 20.0]])
    boxes = np.concatenate([loc, [[4.0, 1.5, 1.6]], [[0.0]]], axis=1)[:, [0, 2, 3, 5, 6]]
    assert rotate_iou_cpu_eval(boxes + [0.72, 0, 0, 0, 0], boxes)[0, 0] == pytest.approx(3.28 / 4.72)


def test_overlap_must_exceed_threshold_strictly():
    # Pedestrian bbox threshold 0.5: a box covering exactly half of the GT (IoU == 0.5) does not match
    gt, dt_exact, dt_above = [], [], []
    for f in range(80):
        gt.append([obj("Pedestrian", bbox=(0, 100, 100, 200), dims=(0.8, 1.7, 0.6))])
        dt_exact.append([obj("Pedestrian", bbox=(0, 100, 100, 150), dims=(0.8, 1.7, 0.6), score=1 - 0.01 * f)])
        dt_above.append([obj("Pedestrian", bbox=(0, 100, 100, 151), dims=(0.8, 1.7, 0.6), score=1 - 0.01 * f)])
    assert evaluate(gt, dt_exact, ("Pedestrian",))["bbox"][0, 0, 0] == 0.0
    assert evaluate(gt, dt_above, ("Pedestrian",))["bbox"][0, 0, 0] == pytest.approx(100.0)


def test_heading_flip_halves_aos():
    # ranks 1, 3, 5, ... flipped by pi: (1 + cos pi) / 2 = 0. Curve point 0 (rank 0 only) has AOS 1, point k >= 1
    # (ranks 0..2k-1, k of them flipped) has AOS 1/2. R11 = (1 + 10 * 0.5) / 11, R40 = 40 * 0.5 / 40.
    gt, dt = eighty_cars(lambda r: {"ry": np.pi * (r % 2), "alpha": np.pi * (r % 2)})
    ap = evaluate(gt, dt)
    np.testing.assert_allclose(ap["aos"][0, :, 0], (1 + 10 * 0.5) / 11 * 100, atol=1e-9)
    np.testing.assert_allclose(ap["aos_R40"][0, :, 0], 50.0, atol=1e-9)
    np.testing.assert_allclose(ap["3d_R40"][0, :, 0], 100.0, atol=1e-9)  # a pi flip keeps the box


def test_aos_needs_alpha():
    gt, dt = eighty_cars(lambda r: {"alpha": -10.0})
    result, ret = kitti_eval.get_official_eval_result([anno(g) for g in gt], [anno(d) for d in dt], "Car")
    assert "aos" not in result and not any("aos" in k for k in ret)


def test_dontcare_region_suppresses_bbox_false_positives():
    gt, dt = eighty_cars()
    dontcare = obj("DontCare", bbox=(40, 90, 160, 160), loc=(-1000, -1000, -1000), dims=(-1, -1, -1), ry=-10,
                   alpha=-10, truncated=-1, occluded=-1)
    fgt, fdt = fp_frames(40, GAP_SCORE, gt_objs=lambda j: [dontcare])
    ap = evaluate(gt + fgt, dt + fdt)
    np.testing.assert_allclose(ap["bbox"][0, :, 0], 100.0, atol=1e-9)  # inside DontCare: not an FP in 2D
    np.testing.assert_allclose(ap["bbox_R40"][0, :, 0], 100.0, atol=1e-9)
    np.testing.assert_allclose(ap["3d"][0, :, 0], R11_WITH_GAP_FPS, atol=1e-9)  # still FPs in BEV / 3D
    np.testing.assert_allclose(ap["bev_R40"][0, :, 0], R40_WITH_GAP_FPS, atol=1e-9)


@pytest.mark.parametrize("cls, neighbour, dims", [("Car", "Van", (4.0, 1.5, 1.6)),
                                                  ("Pedestrian", "Person_sitting", (0.8, 1.7, 0.6))])
def test_neighbouring_class_is_ignored(cls, neighbour, dims):
    gt, dt = eighty_cars(lambda r: {"name": cls, "dims": dims})
    for frame in gt:
        for o in frame:
            o.update(name=cls, dims=dims)
    # a `cls` detection on a `neighbour` GT is neither TP nor FP; `neighbour` detections do not take part at all
    fgt, fdt = fp_frames(40, GAP_SCORE, box_kw={"name": cls, "dims": dims},
                         gt_objs=lambda j: [slot_obj(0, name=neighbour, dims=dims)])
    for frame in fdt:
        frame.append(slot_obj(2, name=neighbour, dims=dims, score=0.99))
    ap = evaluate(gt + fgt, dt + fdt, (cls,))
    for metric in ("bbox", "bev", "3d", "bbox_R40", "bev_R40", "3d_R40"):
        np.testing.assert_allclose(ap[metric][0, :, 0], 100.0, atol=1e-9)
    # the same detections on a third class ('Misc') are FPs
    for frame in fgt:
        frame[0]["name"] = "Misc"
    ap = evaluate(gt + fgt, dt + fdt, (cls,))
    np.testing.assert_allclose(ap["3d"][0, :, 0], R11_WITH_GAP_FPS, atol=1e-9)


def test_small_detections_are_ignored_per_difficulty():
    # 30 px high FPs: below MIN_HEIGHT 40 (easy: ignored), above 25 (moderate / hard: counted)
    gt, dt = eighty_cars()
    fgt, fdt = fp_frames(40, GAP_SCORE, box_kw={"bbox": (50, 100, 150, 130)})
    ap = evaluate(gt + fgt, dt + fdt)
    assert ap["bbox"][0, 0, 0] == pytest.approx(100.0)
    np.testing.assert_allclose(ap["bbox"][0, 1:, 0], R11_WITH_GAP_FPS, atol=1e-9)
    np.testing.assert_allclose(ap["3d_R40"][0, 1:, 0], R40_WITH_GAP_FPS, atol=1e-9)


def _missed_cars(frames, z, y1, height, **kw):
    """Append 4 undetected cars per frame at depth z with a bbox of the given pixel height."""
    for frame in frames:
        frame += [slot_obj(s, loc=(SLOT_X[s], 1.65, z), bbox=(50 + 300 * s, y1, 150 + 300 * s, y1 + height), **kw)
                  for s in range(4)]


def test_difficulty_rules_for_ground_truth():
    # 80 detected easy cars + 80 missed cars that are moderate but not easy: occluded 1 (frames 0-6),
    # bbox exactly 40 px high (easy needs > 40; frames 7-13), truncated 0.3 (easy needs <= 0.15; frames 14-19).
    # Easy ignores them: AP 100. Moderate / hard count them: 80 TPs of 160 GT give 21 thresholds of
    # precision 1 (curve points 0..20): R11 = 6 / 11, R40 = 20 / 40.
    gt, dt = eighty_cars()
    _missed_cars(gt[0:7], 40.0, 200, 60, occluded=1)
    _missed_cars(gt[7:14], 40.0, 200, 40)
    _missed_cars(gt[14:20], 40.0, 200, 60, truncated=0.3)
    ap = evaluate(gt, dt)
    for metric in ("bbox", "bev", "3d"):
        assert ap[metric][0, 0, 0] == pytest.approx(100.0) and ap[metric + "_R40"][0, 0, 0] == pytest.approx(100.0)
        np.testing.assert_allclose(ap[metric][0, 1:, 0], 6 / 11 * 100, atol=1e-9)
        np.testing.assert_allclose(ap[metric + "_R40"][0, 1:, 0], 20 / 40 * 100, atol=1e-9)
    # occlusion 2 is hard only; truncation exactly 0.15 and 41 px stay easy (missed: 80 TPs of 104 easy GT)
    gt, dt = eighty_cars()
    _missed_cars(gt[0:6], 40.0, 200, 41, truncated=0.15)
    _missed_cars(gt[6:20], 60.0, 300, 60, occluded=2)
    ap = evaluate(gt, dt)
    num_points = len(kitti_eval.get_thresholds(1.0 - 0.01 * np.arange(80), 104))  # precision 1 at each
    assert num_points == 32  # rank 0, the ranks at recall k / 40 for k = 1..30 (80 / 104 < 31 / 40), the last TP
    assert ap["bbox_R40"][0, 0, 0] == pytest.approx((num_points - 1) / 40 * 100)
    assert ap["bbox_R40"][0, 1, 0] == pytest.approx(ap["bbox_R40"][0, 0, 0])  # occluded-2 cars not moderate
    assert ap["bbox_R40"][0, 2, 0] == pytest.approx(20 / 40 * 100)  # hard: 80 of 160


def test_three_frames_by_hand():
    # frame 0: GT A + TP 0.9; frame 1: GT B + FP 0.8 + TP 0.7; frame 2: GT C missed + FP 0.95.
    # 3 GT, TP scores [0.9, 0.7] -> thresholds [0.9, 0.7] (2 curve points).
    # t = 0.9: TP 0.9, FP 0.95 -> precision 1/2; t = 0.7: 2 TP, 2 FP -> 1/2.
    # R11 = 0.5 / 11 * 100 (point 0 only), R40 = 0.5 / 40 * 100 (point 1 only).
    far = {"loc": (SLOT_X[3], 1.65, 20.0), "bbox": (950, 100, 1050, 150)}
    gt = [[slot_obj(0)], [slot_obj(0)], [slot_obj(0)]]
    dt = [[slot_obj(0, score=0.9)], [slot_obj(2, score=0.8, **far), slot_obj(0, score=0.7)],
          [slot_obj(2, score=0.95, **far)]]
    ap = evaluate(gt, dt)
    for metric in ("bbox", "bev", "3d"):
        np.testing.assert_allclose(ap[metric][0, :, 0], 0.5 / 11 * 100, atol=1e-9)
        np.testing.assert_allclose(ap[metric + "_R40"][0, :, 0], 0.5 / 40 * 100, atol=1e-9)


def test_rotated_iou_geometry_and_criterion():
    # two 2 x 2 squares, one turned by 45 deg: a regular octagon of area 8 (sqrt 2 - 1)
    square = np.array([[0.0, 0.0, 2.0, 2.0, 0.0]])
    inter = 8 * (np.sqrt(2) - 1)
    turned = square + [0, 0, 0, 0, np.pi / 4]
    assert rotate_iou_cpu_eval(square, turned)[0, 0] == pytest.approx(inter / (8 - inter))
    assert rotate_iou_cpu_eval(square, turned, criterion=2)[0, 0] == pytest.approx(inter)
    # criterion 0 divides by the query box area, 1 by the box area (the devkit kernel's argument order)
    big = np.array([[0.0, 0.0, 4.0, 4.0, 0.0]])
    assert rotate_iou_cpu_eval(square, big, criterion=0)[0, 0] == pytest.approx(4 / 16)
    assert rotate_iou_cpu_eval(square, big, criterion=1)[0, 0] == pytest.approx(1.0)
    # rotation sense: the devkit turns the box's x axis to (cos ry, -sin ry) in (x, z). A long thin strip
    # through the origin at ry = +pi/4 runs along the diagonal of the unit square centred at (1, -1):
    # the square's part within 0.1 of its diagonal has area 1 - (1 - 0.1 sqrt 2)^2; at ry = -pi/4 it misses.
    unit = np.array([[1.0, -1.0, 1.0, 1.0, 0.0]])
    strip = np.array([[0.0, 0.0, 6.0, 0.2, np.pi / 4], [0.0, 0.0, 6.0, 0.2, -np.pi / 4]])
    got = rotate_iou_cpu_eval(unit, strip, criterion=2)[0]
    np.testing.assert_allclose(got, [1 - (1 - 0.1 * np.sqrt(2)) ** 2, 0.0], atol=1e-12)


def test_result_string_layout_and_keys():
    gt, dt = eighty_cars()
    peds = [[obj("Pedestrian", bbox=(1100, 100, 1140, 200), loc=(20.0, 1.65, 20.0), dims=(0.8, 1.7, 0.6))]
            for _ in range(20)]
    gt = [g + p for g, p in zip(gt, peds)]
    result, ret = kitti_eval.get_official_eval_result([anno(g) for g in gt], [anno(d) for d in dt],
                                                      ["Car", "Pedestrian"])
    headers = [line for line in result.splitlines() if "AP@" in line or "AP_R40@" in line]
    assert headers == ["Car AP@0.70, 0.70, 0.70:", "Car AP_R40@0.70, 0.70, 0.70:", "Car AP@0.70, 0.50, 0.50:",
                       "Car AP_R40@0.70, 0.50, 0.50:", "Pedestrian AP@0.50, 0.50, 0.50:",
                       "Pedestrian AP_R40@0.50, 0.50, 0.50:", "Pedestrian AP@0.50, 0.25, 0.25:",
                       "Pedestrian AP_R40@0.50, 0.25, 0.25:"]
    lines = result.splitlines()
    assert lines[1:5] == ["bbox AP:100.0000, 100.0000, 100.0000", "bev  AP:100.0000, 100.0000, 100.0000",
                          "3d   AP:100.0000, 100.0000, 100.0000", "aos  AP:100.00, 100.00, 100.00"]
    assert lines[-4] == "bbox AP:0.0000, 0.0000, 0.0000" and result.endswith("\n")
    assert list(ret)[:3] == ["Car_aos/easy_R40", "Car_aos/moderate_R40", "Car_aos/hard_R40"]
    assert ret["Pedestrian_3d/moderate_R40"] == 0.0 and len(ret) == 24
    # class indices work like names; PR_detail_dict gets the precision curves
    detail = {}
    _, ret_idx = kitti_eval.get_official_eval_result([anno(g) for g in gt], [anno(d) for d in dt], [0, 1], detail)
    assert ret_idx == ret
    assert set(detail) == {"bbox", "bev", "3d", "aos"} and detail["3d"].shape == (2, 3, 2, 41)


def test_no_detections_and_empty_frames():
    gt, _ = eighty_cars()
    empty = [anno([]) for _ in gt]
    result, ret = kitti_eval.get_official_eval_result([anno(g) for g in gt], empty, ["Car", "Cyclist"])
    assert all(v == 0.0 for v in ret.values()) and "aos" not in result


def test_bad_input_raises_one_line_errors():
    gt, dt = eighty_cars()
    gt_annos, dt_annos = [anno(g) for g in gt], [anno(d) for d in dt]
    with pytest.raises(ValueError, match="same length|one dict per frame"):
        kitti_eval.get_official_eval_result(gt_annos, dt_annos[:-1], ["Car"])
    broken = dict(dt_annos[3])
    del broken["score"]
    with pytest.raises(ValueError, match=r"dt_annos\[3\].*score"):
        kitti_eval.get_official_eval_result(gt_annos, dt_annos[:3] + [broken] + dt_annos[4:], ["Car"])
    bad_shape = dict(gt_annos[0], bbox=np.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"gt_annos\[0\]\['bbox'\]"):
        kitti_eval.get_official_eval_result([bad_shape] + gt_annos[1:], dt_annos, ["Car"])
    with pytest.raises(ValueError, match="unknown KITTI class 'Vehicle'"):
        kitti_eval.get_official_eval_result(gt_annos, dt_annos, ["Vehicle"])
