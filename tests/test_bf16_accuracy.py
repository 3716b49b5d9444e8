"""benchmarks/bf16_accuracy.py (issue #14 item 4): the four train x eval precision cells, the goals, the report,
and the commands it runs (bf16 forced through the env variable, fp32 never). The trainings themselves are
replaced by stubs writing KITTI result files: the real ones take ~40 min with emulated bf16."""
from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _load():
    spec = importlib.util.spec_from_file_location("bf16_accuracy", REPO / "benchmarks" / "bf16_accuracy.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


bf = _load()


def _result_text(car: float, ped: float, cyc: float) -> str:
    """A KITTI result.txt with the given moderate 3D AP R40 (other lines filled with 0)."""
    lines = []
    for cls, overlap, mod in (("Car", "0.70, 0.70, 0.70", car), ("Pedestrian", "0.50, 0.50, 0.50", ped),
                              ("Cyclist", "0.50, 0.50, 0.50", cyc)):
        for recall in ("AP", "AP_R40"):
            lines += [f"{cls} {recall}@{overlap}:", "bbox AP:0.0, 0.0, 0.0", "bev  AP:0.0, 0.0, 0.0",
                      f"3d   AP:1.0, {mod if recall == 'AP_R40' else 99.0}, 2.0", "aos  AP:0.00, 0.00, 0.00"]
    return "\n".join(lines) + "\n"


def _write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def test_moderate_map_reads_r40_3d_moderate(tmp_path):
    m_ap, per_class = bf.moderate_map(_write(tmp_path / "result.txt", _result_text(60.0, 30.0, 15.0)))
    assert per_class == {"Car": 60.0, "Pedestrian": 30.0, "Cyclist": 15.0}
    assert m_ap == pytest.approx(35.0)


def test_moderate_map_names_a_file_without_ap_lines(tmp_path):
    bad = _write(tmp_path / "result.txt", "no table here\n")
    with pytest.raises(SystemExit, match="result.txt has no moderate 3D AP R40"):
        bf.moderate_map(bad)


def test_find_result_wants_exactly_one(tmp_path):
    with pytest.raises(SystemExit, match="found 0"):
        bf.find_result(tmp_path)
    _write(tmp_path / "a" / "result.txt", "x")
    assert bf.find_result(tmp_path).parent.name == "a"
    _write(tmp_path / "b" / "result.txt", "x")
    with pytest.raises(SystemExit, match="found 2"):
        bf.find_result(tmp_path)


@pytest.mark.parametrize("argv", [["--frames", "2"], ["--epochs", "0"], ["--label_ratio", "0"],
                                  ["--label_ratio", "1.5"], ["--jobs", "0"]])
def test_bad_arguments_are_refused(argv, capsys):
    with pytest.raises(SystemExit):
        bf.parse_args(argv)
    assert "--frames >= 4" in capsys.readouterr().err


class _StubRuns(bf.Bf16Accuracy):
    """Records the commands and writes the result files the real runs would (Δ: bf16 training -0.5,
    bf16 evaluation of the fp32 checkpoint -0.4, i.e. one goal met and one missed)."""

    MAPS = {"train_fp32": (60.0, 30.0, 15.0), "train_bf16": (59.5, 29.5, 14.5),
            "quickstart_fp32_eval_bf16": (59.6, 29.6, 14.6), "quickstart_bf16_eval_fp32": (59.5, 29.5, 14.5),
            "extra_eval_fp32": (80.0, 70.0, 20.0), "extra_eval_bf16": (80.1, 70.0, 20.0)}

    def __init__(self, args):
        super().__init__(args)
        self.commands = []

    def simulate(self):
        (self.data / "ImageSets").mkdir(parents=True, exist_ok=True)

    def _fake(self, cmd, env, folder: Path, name: str):
        self.commands.append(([str(c) for c in cmd], dict(env)))
        _write(folder / "eval" / "x" / "result.txt", _result_text(*self.MAPS[name]))
        self.wall[name] = 60.0 if name == "train_fp32" else 300.0

    def train(self, precision):
        run_dir = self.out / f"train_{precision}"
        cmd = ["scripts/train.py"] + (["--use_amp"] if precision == "bf16" else [])
        self._fake(cmd, self._env(precision), run_dir, f"train_{precision}")
        return run_dir / "ckpt.pth"

    def evaluate(self, name, cfg_file, ckpt, data, precision):
        out_dir = self.out / "eval" / f"{name}_eval_{precision}"
        cmd = ["scripts/test.py", "--ckpt", ckpt, "--cfg_file", cfg_file] + (["--use_amp"] if precision == "bf16"
                                                                            else [])
        self._fake(cmd, self._env(precision), out_dir, f"{name}_eval_{precision}")
        return bf.find_result(out_dir)


def test_four_cells_goals_and_report(tmp_path, capsys):
    args = bf.parse_args(["--out", str(tmp_path), "--extra_ckpt", "cfgs/x.yaml", str(tmp_path / "c.pth"),
                          str(tmp_path)])
    stub = _StubRuns(args)
    verdict = stub.run()
    assert verdict["train_fp32_eval_fp32"]["delta"] == 0.0
    assert verdict["train_bf16_eval_bf16"]["delta"] == pytest.approx(-0.5)
    assert verdict["train_bf16_eval_bf16"]["within_goal"] is True  # goal 1.0
    assert verdict["train_fp32_eval_bf16"]["delta"] == pytest.approx(-0.4)
    assert verdict["train_fp32_eval_bf16"]["within_goal"] is False  # goal 0.3
    assert verdict["train_bf16_eval_fp32"]["goal"] is None
    assert verdict["extra_eval_bf16"]["delta"] == pytest.approx(0.1 / 3)
    # bf16 runs carry --use_amp and the force variable, fp32 runs neither
    for cmd, env in stub.commands:
        bf16 = "--use_amp" in cmd
        assert env[bf.FORCE_ENV] == ("1" if bf16 else "0")
    assert sum("--use_amp" in cmd for cmd, _ in stub.commands) == 3  # train bf16, eval fp32 ckpt, eval extra
    out = capsys.readouterr().out
    assert "±0.3 MISSED" in out and "±1.0 met" in out and "bf16/fp32 training time 5.00x" in out
    saved = json.loads((tmp_path / "results.json").read_text())
    assert set(saved["cells"]) == {"train_fp32_eval_fp32", "train_fp32_eval_bf16", "train_bf16_eval_bf16",
                                   "train_bf16_eval_fp32", "extra_eval_fp32", "extra_eval_bf16"}
    assert (tmp_path / "results.md").read_text().count("\n| ") >= 6
    pytest.importorskip("matplotlib")
    assert (tmp_path / "bf16_accuracy.png").stat().st_size > 1000


def test_run_logged_passes_the_env_and_names_itself_on_failure(tmp_path):
    log = tmp_path / "run.log"
    seconds = bf.run_logged(["python3", "-c", "import os; print('force=' + os.environ[%r])" % bf.FORCE_ENV], log,
                            {bf.FORCE_ENV: "1"}, threads=1)
    assert seconds >= 0 and "force=1" in log.read_text() and f"{bf.FORCE_ENV}=1 python3" in log.read_text()
    with pytest.raises(SystemExit, match=r"bf16_accuracy: error: command failed \(exit 3\)[\s\S]*boom"):
        bf.run_logged(["python3", "-c", "import sys; print('boom'); sys.exit(3)"], log)
