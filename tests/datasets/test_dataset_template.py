"""collate_batch, the distributed sampler, build_dataloader and DATA_PATH resolution."""
import numpy as np
import pytest

import pcdet_trail.datasets as datasets
from pcdet_trail.datasets import DatasetTemplate, DistributedSampler, build_dataloader
from pcdet_trail.datasets.dataset import ROOT_DIR, resolve_data_path


def sample(num_points, num_boxes, num_voxels, frame_id):
    return {"points": np.ones((num_points, 4), np.float32), "voxel_coords": np.ones((num_voxels, 3), np.int32),
            "voxels": np.ones((num_voxels, 5, 4), np.float32), "voxel_num_points": np.ones(num_voxels, np.int32),
            "gt_boxes": np.full((num_boxes, 8), 2.0, np.float32), "frame_id": frame_id, "calib": object(),
            "image_shape": np.array([375, 1242], np.int32), "use_lead_xyz": True}


def test_collate_batch_layout():
    batch = DatasetTemplate.collate_batch([sample(3, 2, 2, "a"), None, sample(4, 0, 1, "b")])
    assert batch["batch_size"] == 2
    assert batch["points"].shape == (7, 5) and batch["points"][:, 0].tolist() == [0, 0, 0, 1, 1, 1, 1]
    assert batch["voxel_coords"].shape == (3, 4) and batch["voxel_coords"][:, 0].tolist() == [0, 0, 1]
    assert batch["voxels"].shape == (3, 5, 4) and batch["voxel_num_points"].shape == (3,)
    assert batch["gt_boxes"].shape == (2, 2, 8) and (batch["gt_boxes"][1] == 0).all()
    assert batch["frame_id"].tolist() == ["a", "b"] and len(batch["calib"]) == 2
    assert batch["image_shape"].shape == (2, 2) and batch["use_lead_xyz"].tolist() == [True, True]
    assert DatasetTemplate.collate_batch([None, None]) == {"batch_size": 0}
    bad = sample(3, 1, 1, "c")
    bad["image_shape"] = np.array([1, 2, 3])
    with pytest.raises(ValueError, match="key 'image_shape'"):
        DatasetTemplate.collate_batch([sample(3, 1, 1, "a"), bad])


class _Sized:
    def __init__(self, n):
        self.n = n

    def __len__(self):
        return self.n


def test_distributed_sampler_padding_and_merge():
    data = _Sized(10)
    padded = [list(DistributedSampler(data, 4, r, shuffle=False, pad=True)) for r in range(4)]
    assert all(len(p) == 3 for p in padded) and set(sum(padded, [])) == set(range(10))  # 2 repeats
    exact = [list(DistributedSampler(data, 4, r, shuffle=False, pad=False)) for r in range(4)]
    assert sorted(sum(exact, [])) == list(range(10)) and [len(e) for e in exact] == [3, 3, 2, 2]
    assert [len(DistributedSampler(data, 4, r, shuffle=False, pad=False)) for r in range(4)] == [3, 3, 2, 2]
    assert DistributedSampler.merge_ordered(exact) == list(range(10))
    shuffled = DistributedSampler(data, 2, 0, shuffle=True, seed=3)
    first = list(shuffled)
    shuffled.set_epoch(1)
    assert first != list(shuffled) and first == list(DistributedSampler(data, 2, 0, shuffle=True, seed=3))
    with pytest.raises(ValueError, match="rank 2"):
        DistributedSampler(data, 2, 2)


def test_registry_and_build_errors(kitti_cfg, tmp_path):
    assert {"DatasetTemplate", "KittiDataset", "WaymoDataset"} <= set(datasets.__all__)  # plugins may add more
    kitti_cfg.DATASET = "NuScenesDataset"
    with pytest.raises(KeyError, match="DATA_CONFIG.DATASET.*NuScenesDataset"):
        build_dataloader(kitti_cfg, ["Car"], 1, dist=False, root_path=tmp_path, workers=0)
    kitti_cfg.DATASET = "KittiDataset"
    (tmp_path / "ImageSets").mkdir()
    with pytest.raises(FileNotFoundError, match="DB_INFO_PATH file not found.*kitti_dbinfos_train.pkl"):
        build_dataloader(kitti_cfg, ["Car"], 1, dist=False, root_path=tmp_path, workers=0)
    with pytest.raises(ValueError, match="no test frames.*create_"):
        build_dataloader(kitti_cfg, ["Car"], 1, dist=False, root_path=tmp_path, workers=0, training=False)


def test_register_adds_a_plugin_dataset_to_the_registry(kitti_root, kitti_cfg):
    @datasets.register("PluginKitti")
    class PluginKitti(datasets.KittiDataset):
        """A plugin's dataset class, registered from outside the package like a model plugin."""

    try:
        assert datasets.__all__["PluginKitti"] is PluginKitti
        with pytest.raises(ValueError, match="already has 'PluginKitti'"):
            datasets.register("PluginKitti")(type("Other", (datasets.DatasetTemplate,), {}))
        kitti_cfg.DATASET = "PluginKitti"
        dataset, _, _ = build_dataloader(kitti_cfg, ["Car"], 1, dist=False, root_path=kitti_root, workers=0,
                                         training=False)
        assert type(dataset) is PluginKitti and len(dataset) > 0
    finally:
        datasets.__all__.pop("PluginKitti")


def test_data_path_resolution(tmp_path):
    assert resolve_data_path("../data/kitti") == ROOT_DIR / "data" / "kitti"
    assert resolve_data_path(tmp_path) == tmp_path
