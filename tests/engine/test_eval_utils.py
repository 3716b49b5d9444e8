"""Evaluation helpers: KITTI result parsing, checkpoint bookkeeping of --eval_all, result merging."""
import os
import sys

import pytest
from easydict import EasyDict

sys.path.insert(0, os.path.dirname(__file__))

from pcdet_trail.engine import dist as dist_utils  # noqa: E402
from pcdet_trail.engine.eval_utils import (epoch_id_from_ckpt, get_no_evaluated_ckpt, kitti_summary_line,  # noqa: E402
                                           moderate_map, new_recall_metric, parse_kitti_result_str,
                                           statistics_info)

RESULT_STR = """Car AP@0.70, 0.70, 0.70:
bbox AP:90.0000, 80.0000, 70.0000
bev  AP:88.0000, 78.0000, 68.0000
3d   AP:86.0000, 76.0000, 66.0000
aos  AP:89.00, 79.00, 69.00
Car AP_R40@0.70, 0.70, 0.70:
bbox AP:91.0000, 81.0000, 71.0000
bev  AP:89.0000, 79.0000, 69.0000
3d   AP:87.0000, 77.0000, 67.0000
Car AP@0.70, 0.50, 0.50:
bbox AP:90.0000, 80.0000, 70.0000
bev  AP:95.0000, 94.0000, 93.0000
3d   AP:95.0000, 94.0000, 93.0000
Pedestrian AP@0.50, 0.50, 0.50:
bbox AP:60.0000, 50.0000, 40.0000
bev  AP:58.0000, 48.0000, 38.0000
3d   AP:56.0000, 46.0000, 36.0000
Pedestrian AP_R40@0.50, 0.50, 0.50:
bbox AP:61.0000, 51.0000, 41.0000
bev  AP:59.0000, 49.0000, 39.0000
3d   AP:57.0000, 47.0000, 37.0000
"""


def test_parse_kitti_result_keeps_the_strict_overlap_set():
    table = parse_kitti_result_str(RESULT_STR)
    assert table[("Car", "R11", "3d")] == [86.0, 76.0, 66.0]  # not the loose 0.50 set below it
    assert table[("Car", "R40", "bev")] == [89.0, 79.0, 69.0]
    assert table[("Car", "R11", "aos")] == [89.0, 79.0, 69.0]
    assert moderate_map(RESULT_STR) == pytest.approx((76.0 + 46.0) / 2)
    assert moderate_map(RESULT_STR, recall="R40", class_names=["Car"]) == pytest.approx(77.0)
    assert moderate_map("no table here") is None
    assert kitti_summary_line(RESULT_STR, ["Car", "Pedestrian", "Cyclist"]) == \
        "moderate mAP (3D, R11 / R40) over Car, Pedestrian: 61.00 / 62.00"


def test_epoch_id_from_ckpt_is_the_last_number():
    assert epoch_id_from_ckpt("output/x/ckpt/checkpoint_epoch_80.pth") == "80"
    assert epoch_id_from_ckpt("/a/b7/model.pth") == "7"
    assert epoch_id_from_ckpt("/a/b/model.pth") == "no_number"
    assert epoch_id_from_ckpt(None) == "no_number"


def test_get_no_evaluated_ckpt_order_record_and_start_epoch(tmp_path):
    for i, name in enumerate(["checkpoint_epoch_1.pth", "checkpoint_epoch_2.pth", "checkpoint_epoch_3.pth",
                              "checkpoint_epoch_3_optim.pth", "latest_model.pth"]):
        path = tmp_path / name
        path.write_bytes(b"x")
        os.utime(path, ns=(10 ** 9 * (i + 1), 10 ** 9 * (i + 1)))
    record = tmp_path / "eval_list_val.txt"
    record.write_text("1\n")
    assert get_no_evaluated_ckpt(tmp_path, record, 0) == ("2", tmp_path / "checkpoint_epoch_2.pth")
    assert get_no_evaluated_ckpt(tmp_path, record, 3) == ("3", tmp_path / "checkpoint_epoch_3.pth")
    record.write_text("1\n2\n3\n")
    assert get_no_evaluated_ckpt(tmp_path, record, 0) == (-1, None)


def test_recall_statistics_accumulate():
    cfg = EasyDict(MODEL=EasyDict(POST_PROCESSING=EasyDict(RECALL_THRESH_LIST=[0.3, 0.7])))
    metric, disp = new_recall_metric(cfg), {}
    statistics_info(cfg, {"gt": 5, "roi_0.3": 4, "rcnn_0.3": 3, "rcnn_0.7": 1}, metric, disp)
    statistics_info(cfg, {"gt": 2, "rcnn_0.3": 2}, metric, disp)
    assert metric == {"gt_num": 7, "recall_roi_0.3": 4, "recall_rcnn_0.3": 5, "recall_roi_0.7": 0,
                      "recall_rcnn_0.7": 1}
    assert disp == {"recall_0.3": "(4, 5) / 7"}


def test_merge_results_interleaves_ranks_and_drops_padding(monkeypatch):
    frames = [{"frame_id": f"{i:06d}"} for i in range(5)]
    rank_parts = [frames[0::2], frames[1::2] + [frames[0]]]  # 2 ranks, rank 1 padded with frame 0
    monkeypatch.setattr(dist_utils, "all_gather_object", lambda obj: rank_parts)
    assert dist_utils.merge_results_dist(rank_parts[0], 5) == frames
    assert dist_utils.merge_results_dist(rank_parts[0], 5, key="frame_id") == frames
    skipped = [[frames[0], frames[4]], frames[1::2]]  # rank 0 skipped frame 2: no padding cut at `size`
    monkeypatch.setattr(dist_utils, "all_gather_object", lambda obj: skipped)
    assert [f["frame_id"] for f in dist_utils.merge_results_dist(skipped[0], 5, key="frame_id")] == [
        "000000", "000001", "000004", "000003"]
    monkeypatch.setattr(dist_utils, "all_gather_object", lambda obj: [{"gt": 2, "r": 1}, {"gt": 3, "r": 0}])
    assert dist_utils.sum_dicts_dist({"gt": 2, "r": 1}) == {"gt": 5, "r": 1}
