"""pcdet_trail.config: OpenPCDet's cfg semantics, base resolution from anywhere, --set rules, errors."""
import logging
import os
from pathlib import Path

import pytest
from easydict import EasyDict

from pcdet_trail.config import (ConfigError, ROOT_DIR, cfg, cfg_from_list, cfg_from_yaml_file, flatten_config,
                                log_config_to_file, resolve_cfg_path, set_runtime_keys)
from pcdet_trail.datasets import dataset as dataset_module
from pcdet_trail.engine.experiment import copy_cfg_file

DUMPS = Path(__file__).parent / "data" / "reference" / "openpcdet_cfg_dumps.txt"


def _dump_section(name: str) -> list:
    text = DUMPS.read_text()
    return text.split(f"##### {name}\n")[1].split("#####")[0].strip().splitlines()


@pytest.mark.parametrize("name", ["cfgs/kitti_models/second.yaml", "cfgs/kitti_models/pointrcnn.yaml",
                                  "cfgs/kitti_models/pv_rcnn.yaml", "cfgs/waymo_models/centerpoint.yaml"])
def test_merged_cfg_equals_openpcdet_dump_line_for_line(name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # not the repo root: `cfgs/...` must still resolve
    merged = cfg_from_yaml_file(name, EasyDict())
    assert flatten_config(merged) == _dump_section(name)


def test_openpcdet_files_in_cfgs_are_unchanged_copies():
    reference = ROOT_DIR.parent / "shared" / "reference" / "openpcdet_cfgs"  # present beside a CI clone
    if not reference.is_dir():
        reference = None
    for rel in ["dataset_configs/kitti_dataset.yaml", "dataset_configs/waymo_dataset.yaml",
                "kitti_models/second.yaml", "waymo_models/centerpoint.yaml"]:
        ours = ROOT_DIR / "cfgs" / rel
        assert ours.is_file(), rel
        if reference is not None:
            assert ours.read_bytes() == (reference / rel).read_bytes(), rel


def test_base_config_at_nested_level_and_recursive_bases(tmp_path, monkeypatch):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "grand.yaml").write_text("A: 1\nL: [1, 2, 3]\nD: {x: 1, y: 2}\n")
    (tmp_path / "sub" / "base.yaml").write_text("_BASE_CONFIG_: grand.yaml\nB: 2\nD: {y: 5}\n")
    (tmp_path / "child.yaml").write_text(
        "TOP: {_BASE_CONFIG_: sub/base.yaml, L: [9], D: {z: 3}}\nOTHER: {INNER: {_BASE_CONFIG_: sub/grand.yaml}}\n")
    monkeypatch.chdir("/")
    merged = cfg_from_yaml_file(tmp_path / "child.yaml", EasyDict())
    assert merged.TOP.A == 1 and merged.TOP.B == 2
    assert merged.TOP.L == [9]  # lists are replaced, not merged
    assert merged.TOP.D == {"x": 1, "y": 5, "z": 3}  # dicts merge recursively through every level
    assert merged.OTHER.INNER.A == 1
    assert merged.TOP._BASE_CONFIG_ == "sub/base.yaml"


def test_base_resolution_prefers_cwd_then_including_file(tmp_path, monkeypatch):
    (tmp_path / "here").mkdir()
    (tmp_path / "there").mkdir()
    (tmp_path / "here" / "b.yaml").write_text("V: cwd\n")
    (tmp_path / "there" / "b.yaml").write_text("V: file\n")
    (tmp_path / "there" / "c.yaml").write_text("_BASE_CONFIG_: b.yaml\n")
    monkeypatch.chdir(tmp_path / "here")
    assert cfg_from_yaml_file(tmp_path / "there" / "c.yaml", EasyDict()).V == "cwd"
    monkeypatch.chdir(tmp_path)
    assert cfg_from_yaml_file(tmp_path / "there" / "c.yaml", EasyDict()).V == "file"


def test_missing_base_and_cycles_fail_with_one_line_naming_the_file(tmp_path):
    (tmp_path / "a.yaml").write_text("X: {_BASE_CONFIG_: nowhere/missing.yaml}\n")
    with pytest.raises(ConfigError, match="nowhere/missing.yaml") as err:
        cfg_from_yaml_file(tmp_path / "a.yaml", EasyDict())
    assert "\n" not in str(err.value)
    (tmp_path / "p.yaml").write_text("_BASE_CONFIG_: q.yaml\n")
    (tmp_path / "q.yaml").write_text("_BASE_CONFIG_: p.yaml\n")
    with pytest.raises(ConfigError, match="cycle"):
        cfg_from_yaml_file(tmp_path / "p.yaml", EasyDict())
    with pytest.raises(ConfigError, match="not found"):
        cfg_from_yaml_file(tmp_path / "absent.yaml", EasyDict())
    (tmp_path / "bad.yaml").write_text("A: [1, 2\n")
    with pytest.raises(ConfigError, match="bad.yaml"):
        cfg_from_yaml_file(tmp_path / "bad.yaml", EasyDict())


def _second() -> EasyDict:
    return cfg_from_yaml_file("cfgs/kitti_models/second.yaml", EasyDict())


def test_cfg_from_list_openpcdet_semantics():
    c = _second()
    cfg_from_list([
        "OPTIMIZATION.LR", "0.01",
        "OPTIMIZATION.NUM_EPOCHS", "2",
        "DATA_CONFIG.DATA_AUGMENTOR.DISABLE_AUG_LIST", "gt_sampling,random_world_flip",
        "DATA_CONFIG.DATA_SPLIT", "train:val,test:train",
        "MODEL.POST_PROCESSING.RECALL_THRESH_LIST", "0.5,0.7",
        "DATA_CONFIG.DATA_PATH", "/data/my kitti",
        "DATA_CONFIG.FOV_POINTS_ONLY", "False",
    ], c)
    assert c.OPTIMIZATION.LR == 0.01 and c.OPTIMIZATION.NUM_EPOCHS == 2
    assert c.DATA_CONFIG.DATA_AUGMENTOR.DISABLE_AUG_LIST == ["gt_sampling", "random_world_flip"]
    assert c.DATA_CONFIG.DATA_SPLIT == {"train": "val", "test": "train"}
    assert c.MODEL.POST_PROCESSING.RECALL_THRESH_LIST == [0.5, 0.7]
    assert c.DATA_CONFIG.DATA_PATH == "/data/my kitti"
    assert c.DATA_CONFIG.FOV_POINTS_ONLY is False


@pytest.mark.parametrize("pairs, match", [
    (["OPTIMIZATION.NOPE", "1"], "unknown key 'OPTIMIZATION.NOPE'"),
    (["NOPE.LR", "1"], "unknown key 'NOPE'"),
    (["OPTIMIZATION.NUM_EPOCHS", "abc"], "expected int"),
    (["DATA_CONFIG.FOV_POINTS_ONLY", "3"], "expected bool"),
    (["DATA_CONFIG.DATA_SPLIT", "train:val,bogus:x"], "unknown sub-key 'bogus'"),
    (["OPTIMIZATION.LR"], "odd number"),
])
def test_cfg_from_list_errors_name_the_key(pairs, match):
    with pytest.raises(ConfigError, match=match) as err:
        cfg_from_list(pairs, _second())
    assert "\n" not in str(err.value)


def test_runtime_keys_and_log(caplog):
    assert cfg.ROOT_DIR == ROOT_DIR and (ROOT_DIR / "pcdet_trail").is_dir() and cfg.LOCAL_RANK == 0
    c = set_runtime_keys("cfgs/kitti_models/second.yaml", EasyDict())
    assert c.TAG == "second" and c.EXP_GROUP_PATH == "kitti_models"
    c = set_runtime_keys(str(ROOT_DIR / "cfgs/trail_models/sub/x.yaml"), EasyDict())
    assert c.TAG == "x" and c.EXP_GROUP_PATH == "trail_models/sub"
    logger = logging.getLogger("test_cfg_log")
    with caplog.at_level(logging.INFO, logger="test_cfg_log"):
        log_config_to_file(EasyDict(A=1, B={"C": [1, 2]}), logger=logger)
    assert "cfg.A: 1" in caplog.text and "----------- B -----------" in caplog.text and "cfg.B.C: [1, 2]" in caplog.text


def test_set_may_add_the_label_ratio_keys_only():
    c = _second()
    cfg_from_list(["DATA_CONFIG.LABEL_RATIO", "0.2", "DATA_CONFIG.LABEL_RATIO_SEED", "3",
                   "DATA_CONFIG.UNLABELED", "True"], c)
    assert c.DATA_CONFIG.LABEL_RATIO == 0.2 and c.DATA_CONFIG.LABEL_RATIO_SEED == 3 and c.DATA_CONFIG.UNLABELED is True
    with pytest.raises(ConfigError, match="expected float"):
        cfg_from_list(["DATA_CONFIG.LABEL_RATIO", "all"], _second())
    with pytest.raises(ConfigError, match="unknown key 'DATA_CONFIG.LABEL_RATIOS'"):
        cfg_from_list(["DATA_CONFIG.LABEL_RATIOS", "0.2"], _second())


def test_one_resolver_for_cfg_files_bases_and_copies(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    second = ROOT_DIR / "cfgs" / "kitti_models" / "second.yaml"
    assert resolve_cfg_path("cfgs/kitti_models/second.yaml") == second  # the repository root
    assert resolve_cfg_path("kitti_models/second.yaml") == second  # OpenPCDet's tools/-relative cfgs/
    (tmp_path / "kitti_models").mkdir()
    (tmp_path / "kitti_models" / "second.yaml").write_text("A: 1\n")
    assert resolve_cfg_path("kitti_models/second.yaml") == tmp_path / "kitti_models" / "second.yaml"  # cwd first
    assert resolve_cfg_path("nope.yaml") is None
    copy_cfg_file("cfgs/kitti_models/second.yaml", tmp_path)
    assert (tmp_path / "second.yaml").read_bytes() == second.read_bytes()
    assert dataset_module.ROOT_DIR is ROOT_DIR


def test_set_makes_an_optional_keys_missing_block_on_the_way():
    """MODEL.TRAIL.HEALTH.INTERVAL on a TraIL-Det cfg without a HEALTH block: the block is made; a typo is not."""
    c = cfg_from_yaml_file(str(ROOT_DIR / "cfgs/trail_models/second_tiny_kitti.yaml"), EasyDict())
    assert "HEALTH" not in c.MODEL.TRAIL
    cfg_from_list(["MODEL.TRAIL.HEALTH.INTERVAL", "20", "MODEL.TRAIL.DESCRIPTOR.ROWS", "point"], c)
    assert c.MODEL.TRAIL.HEALTH == {"INTERVAL": 20} and c.MODEL.TRAIL.DESCRIPTOR.ROWS == "point"
    with pytest.raises(ConfigError, match="unknown key 'MODEL.TRAIL.HEALTHY'"):
        cfg_from_list(["MODEL.TRAIL.HEALTHY.INTERVAL", "20"], c)
    with pytest.raises(ConfigError, match="expected int"):
        cfg_from_list(["MODEL.TRAIL.HEALTH.WARMUP", "soon"], c)
