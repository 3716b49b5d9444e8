"""Two CPU processes (torchrun, Gloo) on the tiny simulated data: parameters identical on both ranks after
training, rank-0-only outputs, and the distributed evaluation equal to a single-process one."""
import os
import pickle
import subprocess
import sys

import numpy as np
import pytest
import torch

sys.path.insert(0, os.path.dirname(__file__))
import engine_tiny_plugin  # noqa: E402
from engine_subprocess import HERE, REPO, plugin_env, run_script  # noqa: E402

from pcdet_trail.engine import dist as dist_utils  # noqa: E402
from pcdet_trail.engine.dist_launch import port_is_free, random_free_port, torchrun_command  # noqa: E402
from pcdet_trail.engine.tb_logger import scalar_files  # noqa: E402


def _launch(script, nprocs, *args, env, timeout=180):
    cmd = [sys.executable, "-m", "pcdet_trail.engine.dist_launch", str(script), str(nprocs), *map(str, args)]
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)


def _load_annos(path):
    with open(path, "rb") as f:
        return pickle.load(f)


def _assert_same_annos(a, b):
    assert [x["frame_id"] for x in a] == [x["frame_id"] for x in b]
    for x, y in zip(a, b):
        assert list(x["name"]) == list(y["name"])
        np.testing.assert_allclose(x["boxes_lidar"], y["boxes_lidar"], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(x["score"], y["score"], rtol=1e-5, atol=1e-6)


@pytest.fixture(scope="module")
def dist_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("dist")
    cfg_file = engine_tiny_plugin.write_tiny_cfg(root, epochs=2, num_frames=4, batch_size=1)
    out = root / "out"
    env = plugin_env(ENGINE_TEST_DUMP=str(root / "dump"))
    proc = _launch(HERE / "engine_dist_worker.py", 2, "--cfg_file", cfg_file, "--output_dir", out, "--workers", 0,
                   "--batch_size", 2, "--sync_bn", env=env)
    assert proc.returncode == 0, (proc.stdout[-2000:], proc.stderr[-4000:])
    return root, cfg_file, out, proc


def test_parameters_identical_on_both_ranks(dist_run):
    root, _, out, proc = dist_run
    rank0, rank1 = (torch.load(root / "dump" / f"rank{r}.pt", weights_only=False) for r in (0, 1))
    assert rank0["it"] == rank1["it"] == 4  # 4 frames / (1 per rank x 2 ranks) = 2 steps x 2 epochs
    assert rank0["state"].keys() == rank1["state"].keys()
    for key in rank0["state"]:
        assert torch.equal(rank0["state"][key], rank1["state"][key]), key
    init = torch.load(out / "ckpt" / "checkpoint_epoch_1.pth", weights_only=True)["model_state"]
    assert any(not torch.equal(init[k], rank0["state"][k]) for k in init)  # it did train in epoch 2
    assert "--rdzv_endpoint=localhost:" in proc.stdout and "--nproc_per_node=2" in proc.stdout


def test_only_rank0_writes_and_sync_bn_falls_back_on_cpu(dist_run):
    _, _, out, proc = dist_run
    assert len(list(out.glob("log_train_*.txt"))) == 1
    assert len(scalar_files(out / "tensorboard")) == 1
    assert sorted(p.name for p in (out / "ckpt").glob("*.pth")) == ["checkpoint_epoch_1.pth", "checkpoint_epoch_2.pth"]
    log = next(out.glob("log_train_*.txt")).read_text()
    assert "total_batch_size: 2" in log and "processes=2" in log
    assert "SyncBatchNorm needs CUDA" in log


def test_distributed_evaluation_equals_single_process(dist_run, tmp_path):
    root, cfg_file, out, _ = dist_run
    ckpt = out / "ckpt" / "checkpoint_epoch_2.pth"
    dist_annos = _load_annos(out / "eval" / "eval_with_train" / "epoch_2" / "val" / "result.pkl")
    rank0 = torch.load(root / "dump" / "rank0.pt", weights_only=False)
    single = run_script("test.py", "--cfg_file", cfg_file, "--output_dir", tmp_path / "single", "--workers", 0,
                        "--ckpt", ckpt, "--batch_size", 1)
    assert single.returncode == 0, single.stderr[-3000:]
    single_dir = tmp_path / "single" / "eval" / "epoch_2" / "val" / "default"
    single_annos = _load_annos(single_dir / "result.pkl")
    assert len(single_annos) == 4
    _assert_same_annos(dist_annos, single_annos)
    log = next(single_dir.glob("log_eval_*.txt")).read_text()
    for key in ("centre_recall", "centre_precision"):
        value = rank0["eval"]["2"][key]
        assert f"centre {key.split('_')[1]}@1m: {value:.4f}" in log

    proc = subprocess.run(["bash", str(REPO / "scripts" / "dist_test.sh"), "2", "--cfg_file", str(cfg_file),
                           "--output_dir", str(tmp_path / "dist"), "--workers", "0", "--ckpt", str(ckpt),
                           "--batch_size", "2"], cwd=REPO / "scripts", env=plugin_env(), capture_output=True,
                          text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    dist_test_annos = _load_annos(tmp_path / "dist" / "eval" / "epoch_2" / "val" / "default" / "result.pkl")
    _assert_same_annos(dist_test_annos, single_annos)


def test_dist_scripts_help_documents_multi_node():
    for script in ("dist_train.sh", "dist_test.sh"):
        proc = subprocess.run(["bash", str(REPO / "scripts" / script), "--help"], capture_output=True, text=True)
        assert proc.returncode == 0 and "NNODES" in proc.stdout and "NGPUS" in proc.stdout


def test_torchrun_command_and_ports(monkeypatch):
    port = random_free_port()
    assert 10000 <= port < 59152 and port_is_free(port)
    cmd = torchrun_command("train.py", 4, ["--cfg_file", "x.yaml"], {"MASTER_PORT": "23456"})
    assert cmd[1:] == ["-m", "torch.distributed.run", "--nproc_per_node=4", "--rdzv_endpoint=localhost:23456",
                       "train.py", "--launcher", "pytorch", "--cfg_file", "x.yaml"]
    multi = torchrun_command("train.py", 8, [], {"NNODES": "2", "NODE_RANK": "1", "MASTER_ADDR": "n0",
                                                 "MASTER_PORT": "29500", "TORCHRUN_ARGS": "--max_restarts=1"})
    assert multi[3:9] == ["--nproc_per_node=8", "--nnodes=2", "--node_rank=1", "--master_addr=n0",
                          "--master_port=29500", "--max_restarts=1"]
    with pytest.raises(ValueError, match="NODE_RANK"):
        torchrun_command("train.py", 8, [], {"NNODES": "2"})


def test_single_process_helpers_without_a_process_group():
    assert dist_utils.all_gather_object({"a": 1}) == [{"a": 1}]
    assert dist_utils.merge_results_dist([1, 2, 3], 2) == [1, 2]
    assert dist_utils.sum_dicts_dist({"gt": 3}) == {"gt": 3}
    assert dist_utils.average_reduce_values([1.5, 2.0]) == [1.5, 2.0]
    assert dist_utils.all_ranks_true(False, torch.device("cpu")) is False
    assert dist_utils.default_backend() == ("nccl" if torch.cuda.is_available() else "gloo")


def test_launcher_pytorch_without_torchrun_is_a_clear_error(monkeypatch):
    for key in dist_utils.TORCHRUN_ENV:
        monkeypatch.delenv(key, raising=False)
    with pytest.raises(ValueError, match="torchrun"):
        dist_utils.init_dist_pytorch(18888, None)
