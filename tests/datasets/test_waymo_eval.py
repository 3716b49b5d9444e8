"""Waymo AP / APH without TensorFlow: hand-computed cases, levels, Hungarian matching, OpenPCDet interface."""
from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from scipy.optimize import linear_sum_assignment

from pcdet_trail.datasets.waymo import waymo_eval as we

torch.set_num_threads(1)

VEHICLE = (4.0, 2.0, 1.5)
PEDESTRIAN = (1.0, 1.0, 1.8)
KEY = "OBJECT_TYPE_TYPE_{}_LEVEL_{}/{}"


def box(x, y=0.0, dims=VEHICLE, heading=0.0, z=1.0):
    return [x, y, z, *dims, heading]


def gt_frame(boxes, names=None, points=None, difficulty=None):
    n = len(boxes)
    return {"name": np.array(names or ["Vehicle"] * n),
            "gt_boxes_lidar": np.array(boxes, dtype=np.float64).reshape(n, 7),
            "difficulty": np.array(difficulty or [0] * n), "num_points_in_gt": np.array(points or [100] * n)}


def pd_frame(boxes, scores, names=None):
    n = len(boxes)
    return {"name": np.array(names or ["Vehicle"] * n), "score": np.array(scores, dtype=np.float32),
            "boxes_lidar": np.array(boxes, dtype=np.float32).reshape(n, 7)}


def run(preds, gts, classes=("Vehicle", "Pedestrian", "Cyclist"), **kw):
    ret = we.OpenPCDetWaymoDetectionMetricsEstimator().waymo_evaluation(preds, gts, list(classes),
                                                                        fake_gt_infos=False, **kw)
    return {k: v[0] for k, v in ret.items()}


def ten_vehicles(heading_of=lambda i: 0.0, shift=0.0, dims=VEHICLE):
    """10 frames, one vehicle each at x = 10 i, detected with score 0.9 (x shifted, heading changed)."""
    gts = [gt_frame([box(10.0 * i, dims=dims)]) for i in range(10)]
    preds = [pd_frame([box(10.0 * i + shift, dims=dims, heading=heading_of(i))], [0.9]) for i in range(10)]
    return preds, gts


def test_perfect_detection_gives_ap_1_and_keys():
    ret = run(*ten_vehicles())
    types = ("VEHICLE", "PEDESTRIAN", "SIGN", "CYCLIST")
    assert list(ret) == [KEY.format(t, lv, m) for t in types for lv in (1, 2) for m in ("AP", "APH", "APL")]
    for level in (1, 2):
        for metric in ("AP", "APH", "APL"):
            assert ret[KEY.format("VEHICLE", level, metric)] == pytest.approx(1.0, abs=1e-6)
    assert ret[KEY.format("PEDESTRIAN", 2, "AP")] == 0.0 and ret[KEY.format("SIGN", 1, "APH")] == 0.0


def test_heading_flip_halves_aph():
    # half of the detections turned by pi: heading accuracy 1 - pi / pi = 0, the IoU is unchanged.
    # At cutoffs <= 0.9: precision 1, recall 1, heading-weighted precision (5 * 1 + 5 * 0) / 10 = 1/2;
    # above: recall 0 -> precision 1. The envelope is flat, so AP = 1 and APH = 1/2.
    ret = run(*ten_vehicles(heading_of=lambda i: np.pi * (i % 2)))
    assert ret[KEY.format("VEHICLE", 1, "AP")] == pytest.approx(1.0, abs=1e-6)
    assert ret[KEY.format("VEHICLE", 1, "APH")] == pytest.approx(0.5, abs=1e-6)
    # a quarter turn of a square-footprint box keeps IoU 1 and gives accuracy 1/2 for every match: APH 1/2
    ret = run(*ten_vehicles(heading_of=lambda i: np.pi / 2, dims=(3.0, 3.0, 1.5)))
    assert ret[KEY.format("VEHICLE", 2, "APH")] == pytest.approx(0.5, abs=1e-6)


def test_heading_accuracy_wraps_to_pi():
    np.testing.assert_allclose(we.heading_accuracy(np.array([np.pi - 0.1, np.pi / 2, 3 * np.pi]),
                                                   np.array([-np.pi + 0.1, 0.0, 0.0])),
                               [1 - 0.2 / np.pi, 0.5, 0.0], atol=1e-12)


def test_shifted_box_flips_ap_across_iou_threshold():
    # a 4 m long vehicle shifted by s along x: IoU = (4 - s) / (4 + s): 0.70 -> 0.702 >= 0.7, 0.72 -> 0.695
    iou = we.boxes_iou3d_waymo(np.array([box(0.72)]), np.array([box(0.0)]))[0, 0]
    assert iou == pytest.approx(3.28 / 4.72)
    assert run(*ten_vehicles(shift=0.70))[KEY.format("VEHICLE", 1, "AP")] == pytest.approx(1.0, abs=1e-6)
    assert run(*ten_vehicles(shift=0.72))[KEY.format("VEHICLE", 1, "AP")] == 0.0


def test_iou_equal_to_threshold_matches():
    # waymo matches when IoU >= threshold (KITTI needs >): a pedestrian box covering half of the GT, IoU 0.5
    gts = [gt_frame([box(0.0, dims=PEDESTRIAN)], names=["Pedestrian"])]
    preds = [pd_frame([box(0.0, 0.25, dims=(1.0, 0.5, 1.8))], [0.8], names=["Pedestrian"])]
    assert we.boxes_iou3d_waymo(preds[0]["boxes_lidar"], gts[0]["gt_boxes_lidar"])[0, 0] == pytest.approx(0.5)
    assert run(preds, gts)[KEY.format("PEDESTRIAN", 1, "AP")] == pytest.approx(1.0, abs=1e-6)


def test_three_frames_by_hand():
    # frame 0: GT + TP 0.855; frame 1: GT + FP 0.755 + TP 0.555; frame 2: GT missed + FP 0.355.
    # (recall, precision) per cutoff range: <= .355: (2/3, 1/2); <= .555: (2/3, 2/3); <= .755: (1/3, 1/2);
    # <= .855: (1/3, 1); above: (0, 1). Max precision per recall: {0: 1, 1/3: 1, 2/3: 2/3}.
    # waymo samples the envelope every 0.05 from recall 2/3 down: precision 2/3 on [2/3 - 0.3, 2/3]
    # (area 0.2), a trapezoid from 2/3 to 1 over the last 1/30 (area 1/36), precision 1 on [0, 1/3].
    gts = [gt_frame([box(0.0)]), gt_frame([box(0.0)]), gt_frame([box(0.0)])]
    preds = [pd_frame([box(0.0)], [0.855]), pd_frame([box(30.0), box(0.0)], [0.755, 0.555]),
             pd_frame([box(30.0)], [0.355])]
    expected = 0.2 + 1 / 36 + 1 / 3
    ret = run(preds, gts)
    assert ret[KEY.format("VEHICLE", 1, "AP")] == pytest.approx(expected, abs=1e-6)
    assert ret[KEY.format("VEHICLE", 1, "APH")] == pytest.approx(expected, abs=1e-6)
    assert we.compute_mean_average_precision([0.5, 2 / 3, 0.5, 1.0, 1.0], [2 / 3, 2 / 3, 1 / 3, 1 / 3, 0.0]) == \
        pytest.approx(expected, abs=1e-6)


def test_levels_and_point_counts():
    # GT: A (100 points, level 1), B (3 points -> level 2), C (0 points: dropped), D (labelled level 2).
    gts = [gt_frame([box(0.0), box(10.0), box(20.0), box(30.0)], points=[100, 3, 0, 50], difficulty=[0, 0, 0, 2])]
    only_a = [pd_frame([box(0.0)], [0.9])]
    ret = run(only_a, gts)
    assert ret[KEY.format("VEHICLE", 1, "AP")] == pytest.approx(1.0, abs=1e-6)  # B and D are not level-1 FNs
    # level 2: recall 1/3 (A of A, B, D), precision 1 -> 1/3 of area under precision 1
    assert ret[KEY.format("VEHICLE", 2, "AP")] == pytest.approx(1 / 3, abs=1e-6)
    # a prediction matched to a level-2 GT is a TP at level 1 as well (waymo's rule): still AP 1 there
    a_and_b = [pd_frame([box(0.0), box(10.0)], [0.9, 0.9])]
    ret = run(a_and_b, gts)
    assert ret[KEY.format("VEHICLE", 1, "AP")] == pytest.approx(1.0, abs=1e-6)
    assert ret[KEY.format("VEHICLE", 2, "AP")] == pytest.approx(2 / 3, abs=1e-6)
    # class filter: GT of classes not asked for are dropped, predictions are kept (as OpenPCDet)
    ret = run(only_a, gts, classes=("Pedestrian",))
    assert ret[KEY.format("VEHICLE", 1, "AP")] == 0.0


def test_hungarian_matching_beats_greedy():
    # GT1 at x = 0, GT2 at x = 0.3 (1 m pedestrians along x, IoU of a shift d is (1 - d) / (1 + d)).
    # A (0.9) at x = 0.1: IoU 0.818 with GT1, 0.667 with GT2; B (0.8) at x = -0.2: 0.667 with GT1, 0.333 with GT2.
    # Max total IoU pairs A-GT2 and B-GT1 (two TPs); a greedy matcher would give A-GT1 and leave B an FP.
    def ped(x):
        return box(x, dims=PEDESTRIAN)
    gts = [gt_frame([ped(0.0), ped(0.3)], names=["Pedestrian"] * 2)]
    preds = [pd_frame([ped(0.1), ped(-0.2)], [0.9, 0.8], names=["Pedestrian"] * 2)]
    ret = run(preds, gts)
    assert ret[KEY.format("PEDESTRIAN", 1, "AP")] == pytest.approx(1.0, abs=1e-6)
    pd = (np.zeros(2, np.int64), np.array([ped(0.1), ped(-0.2)]), np.array([0.9, 0.8], np.float32))
    counts = we.match_type(pd[0], pd[1], pd[2], np.zeros(2, np.int64), np.array([ped(0.0), ped(0.3)]),
                           np.ones(2), 0.5, we.score_cutoffs())
    np.testing.assert_array_equal(counts["tp"][[80, 85, 90, 91]], [2, 1, 1, 0])
    np.testing.assert_array_equal(counts["fp"][[80, 85, 90, 91]], [0, 0, 0, 0])


def _brute_force(pd_frame_id, pd_boxes, pd_score, gt_frame_id, gt_boxes, gt_diff, thresh):
    """Per frame and cutoff: one Hungarian matching on the full IoU matrix (the definition, no shortcuts)."""
    cutoffs = we.score_cutoffs()
    tp, fp, ha = np.zeros(101), np.zeros(101), np.zeros(101)
    fn = {1: np.zeros(101), 2: np.zeros(101)}
    for f in np.union1d(pd_frame_id, gt_frame_id):
        pm, gm = np.flatnonzero(pd_frame_id == f), np.flatnonzero(gt_frame_id == f)
        iou = we.boxes_iou3d_waymo(pd_boxes[pm], gt_boxes[gm]).astype(np.float32)
        for k, cutoff in enumerate(cutoffs):
            keep = pd_score[pm] >= cutoff
            weight = np.where(iou[keep] >= np.float32(thresh), np.round(iou[keep].astype(np.float64) * 1e6), 0)
            rows, cols = linear_sum_assignment(weight, maximize=True)
            ok = weight[rows, cols] > 0
            matched = np.zeros(len(gm), bool)
            matched[cols[ok]] = True
            tp[k] += ok.sum()
            fp[k] += keep.sum() - ok.sum()
            ha[k] += we.heading_accuracy(pd_boxes[pm[keep][rows[ok]], 6], gt_boxes[gm[cols[ok]], 6]).sum()
            for level in (1, 2):
                fn[level][k] += (~matched & (gt_diff[gm] <= level)).sum()
    return tp, fp, fn, ha


def test_component_matching_equals_brute_force_hungarian():
    rng = np.random.default_rng(0)
    gt_boxes, gt_frames, pd_boxes, pd_frames = [], [], [], []
    for f in range(12):
        n = rng.integers(1, 7)
        g = np.array([box(x, y, dims=PEDESTRIAN, heading=h) for x, y, h in
                      zip(rng.uniform(0, 6, n), rng.uniform(0, 3, n), rng.uniform(-3, 3, n))])
        p = np.concatenate([g + rng.normal(0, 0.15, g.shape) * [1, 1, 0.2, 0, 0, 0, 1],
                            g[: n // 2] + [0.25, 0, 0, 0, 0, 0, 0]])  # near-duplicates compete for GT
        gt_boxes.append(g), pd_boxes.append(p)
        gt_frames.append(np.full(len(g), f)), pd_frames.append(np.full(len(p), f))
    gt_boxes, pd_boxes = np.concatenate(gt_boxes), np.concatenate(pd_boxes)
    gt_frames, pd_frames = np.concatenate(gt_frames), np.concatenate(pd_frames)
    scores = rng.uniform(0, 1, len(pd_boxes)).astype(np.float32)
    diff = rng.choice([1, 2], len(gt_boxes))
    got = we.match_type(pd_frames, pd_boxes, scores, gt_frames, gt_boxes, diff, 0.5, we.score_cutoffs())
    tp, fp, fn, ha = _brute_force(pd_frames, pd_boxes, scores, gt_frames, gt_boxes, diff, 0.5)
    assert tp.max() > 0 and (np.diff(tp) != 0).sum() > 10  # a non-trivial curve
    np.testing.assert_array_equal(got["tp"], tp)
    np.testing.assert_array_equal(got["fp"], fp)
    np.testing.assert_array_equal(got["fn_l1"], fn[1])
    np.testing.assert_array_equal(got["fn_l2"], fn[2])
    np.testing.assert_allclose(got["ha"], ha, atol=1e-9)


def test_interface_conversions():
    preds, gts = ten_vehicles()
    base = run(preds, gts)
    # fake-LiDAR GT boxes [x, y, z_bottom, w, l, h, r] with fake_gt_infos=True give the same result
    fake = []
    for g in gts:
        b = g["gt_boxes_lidar"].copy()
        fake_b = np.stack([b[:, 0], b[:, 1], b[:, 2] - b[:, 5] / 2, b[:, 4], b[:, 3], b[:, 5], -b[:, 6] - np.pi / 2], 1)
        fake.append(dict(g, gt_boxes_lidar=fake_b))
    before = [f["gt_boxes_lidar"].copy() for f in fake]
    ret = we.OpenPCDetWaymoDetectionMetricsEstimator().waymo_evaluation(preds, fake, ["Vehicle"], fake_gt_infos=True)
    assert ret[KEY.format("VEHICLE", 1, "AP")] == [pytest.approx(1.0, abs=1e-6)]
    assert all(np.array_equal(b, f["gt_boxes_lidar"]) for b, f in zip(before, fake))  # inputs untouched
    # info dicts holding 'annos', 9-column boxes and logit scores (> 1: squashed by a sigmoid)
    wrapped = [{"annos": dict(g, gt_boxes_lidar=np.pad(g["gt_boxes_lidar"], ((0, 0), (0, 2))))} for g in gts]
    logits = [dict(p, score=np.array([5.0], np.float32)) for p in preds]
    assert run(logits, wrapped) == base
    # the distance mask drops far boxes: a missed GT 200 m away stops counting with distance_thresh=100
    far = [gt_frame([box(10.0 * i), box(200.0)]) for i in range(10)]
    assert run(preds, far)[KEY.format("VEHICLE", 1, "AP")] == pytest.approx(0.5, abs=1e-6)
    assert run(preds, far, distance_thresh=100)[KEY.format("VEHICLE", 1, "AP")] == pytest.approx(1.0, abs=1e-6)


def test_bad_input_raises_one_line_errors():
    preds, gts = ten_vehicles()
    estimator = we.OpenPCDetWaymoDetectionMetricsEstimator()
    with pytest.raises(ValueError, match="one entry per frame"):
        estimator.waymo_evaluation(preds[:-1], gts, ["Vehicle"])
    no_points = [{k: v for k, v in g.items() if k != "num_points_in_gt"} for g in gts]
    with pytest.raises(ValueError, match=r"gt_infos\[0\].*num_points_in_gt"):
        estimator.waymo_evaluation(preds, no_points, ["Vehicle"])
    with pytest.raises(ValueError, match="unknown Waymo class.*'Car'"):
        estimator.waymo_evaluation([dict(p, name=np.array(["Car"])) for p in preds], gts, ["Vehicle"])
    with pytest.raises(ValueError, match=r"prediction_infos\[0\]\['boxes_lidar'\].*\(1, 7\+\)"):
        estimator.waymo_evaluation([dict(p, boxes_lidar=np.zeros((1, 5))) for p in preds], gts, ["Vehicle"])


def test_command_line(tmp_path, capsys):
    preds, gts = ten_vehicles()
    infos = []
    for i, g in enumerate(gts):  # every 2nd info is evaluated with --sampled_interval 2
        infos.append({"frame_id": f"seq_{i:03d}", "annos": g})
    with open(tmp_path / "result.pkl", "wb") as f:
        pickle.dump(preds[::2], f)
    with open(tmp_path / "infos.pkl", "wb") as f:
        pickle.dump(infos, f)
    ret = we.main(["--pred_infos", str(tmp_path / "result.pkl"), "--gt_infos", str(tmp_path / "infos.pkl"),
                   "--class_names", "Vehicle", "--sampled_interval", "2"])
    out = capsys.readouterr().out
    assert "OBJECT_TYPE_TYPE_VEHICLE_LEVEL_2/APH: 1.0000 \n" in out
    assert ret[KEY.format("VEHICLE", 1, "AP")][0] == pytest.approx(1.0, abs=1e-6)
    with pytest.raises(FileNotFoundError, match="--pred_infos"):
        we.main(["--pred_infos", str(tmp_path / "missing.pkl"), "--gt_infos", str(tmp_path / "infos.pkl")])
