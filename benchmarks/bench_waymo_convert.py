"""Raw Waymo segments -> OpenPCDet's processed layout: ours (no TensorFlow) against OpenPCDet's converter.

    python benchmarks/bench_waymo_convert.py [--segments 2] [--frames 4] [--azimuth_steps 2650] [--out DIR]

Input: segments written by the project's simulator (`--format waymo_raw`: Frame records with the five lidars'
range images, both returns, calibrations, the TOP lidar's per-pixel pose, laser labels); `--azimuth_steps 2650` is
the width of Waymo's TOP range image (64 x 2650), so a frame is as large as a real one.

Rows, each at one thread (`OMP_NUM_THREADS=1`, one segment at a time, as one `--workers` process does):
* ours: `pcdet_trail.datasets.waymo.raw.convert.convert_raw_data` (protobuf + numpy), once with the records'
  CRC-32C in numpy and once with google-crc32c (the default when installed: `pcdet_trail/datasets/waymo/raw/crc32c.py`);
* OpenPCDet: its `pcdet/datasets/waymo/waymo_utils.py::process_single_sequence` run unchanged under TensorFlow
  with waymo-open-dataset's `frame_utils` / `range_image_utils` / `transform_utils` (also unchanged) on the same
  files, in the same run, timed inside the child after TensorFlow's import. It runs when three variables are
  set (none is a dependency of this project): `WAYMO_TF_PYTHON` (a Python with `tensorflow` and `grpcio-tools`),
  `OPENPCDET_ROOT` (an OpenPCDet checkout), `WAYMO_OD_ROOT` (a waymo-open-dataset checkout, whose `.proto` files
  are compiled with protoc); otherwise the table says why it is missing.

Reported: frames per second per core (frames / CPU seconds of the converting process) and per wall second, and
the ratio ours / OpenPCDet. Before the table, both outputs are compared (pkl bytes, point arrays) when both ran.
"""
from __future__ import annotations

import argparse
import ast
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, Optional

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pcdet_trail.datasets.synthetic import waymo_raw_writer  # noqa: E402
from pcdet_trail.datasets.waymo.raw import convert  # noqa: E402

ORACLE_ENV = ("WAYMO_TF_PYTHON", "OPENPCDET_ROOT", "WAYMO_OD_ROOT")
PROTOS = ["dataset.proto", "label.proto", "protos/map.proto", "protos/vector.proto", "protos/keypoint.proto"]
UTILS = ["frame_utils.py", "range_image_utils.py", "transform_utils.py"]
# run by WAYMO_TF_PYTHON: argv = oracle tree, raw_data folder, output folder; prints {"frames", "wall_s", "cpu_s"}
ORACLE_DRIVER = """
import json, sys, time
from pathlib import Path
sys.path.insert(0, sys.argv[1])
from pcdet.datasets.waymo import waymo_utils
wall, cpu, frames = time.perf_counter(), time.process_time(), 0
for f in sorted(Path(sys.argv[2]).glob("*.tfrecord")):
    frames += len(waymo_utils.process_single_sequence(f, Path(sys.argv[3]), sampled_interval=1, has_label=True))
print(json.dumps({"frames": frames, "wall_s": time.perf_counter() - wall, "cpu_s": time.process_time() - cpu}))
"""


def oracle_paths() -> Optional[Dict[str, str]]:
    """The three oracle variables, or None where one is unset."""
    values = {k: os.environ.get(k, "") for k in ORACLE_ENV}
    return values if all(values.values()) else None


def _drop_info_with_name_source(openpcdet_root: Path) -> str:
    """OpenPCDet's `common_utils.drop_info_with_name` alone (the rest of common_utils pulls in torch's CUDA ops)."""
    source = (openpcdet_root / "pcdet/utils/common_utils.py").read_text()
    node = next(n for n in ast.parse(source).body if getattr(n, "name", "") == "drop_info_with_name")
    return "import numpy as np\n\n" + ast.get_source_segment(source, node) + "\n"


def openpcdet_tree(root: Path, tf_python: str, openpcdet_root: Path, waymo_od_root: Path) -> Path:
    """A sys.path folder holding waymo_open_dataset (protoc-built from its checkout) and OpenPCDet's waymo_utils."""
    src, pkg = root / "src", root / "pkg"
    waymo_src = waymo_od_root / "src" / "waymo_open_dataset"
    for name in PROTOS:
        (src / "waymo_open_dataset" / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(waymo_src / name, src / "waymo_open_dataset" / name)
    pkg.mkdir(parents=True)
    subprocess.run([tf_python, "-m", "grpc_tools.protoc", "-I", str(src), "--python_out", str(pkg)]
                   + [str(src / "waymo_open_dataset" / n) for n in PROTOS], check=True)
    for folder in ("waymo_open_dataset", "waymo_open_dataset/protos", "waymo_open_dataset/utils", "pcdet",
                   "pcdet/utils", "pcdet/datasets", "pcdet/datasets/waymo"):
        (pkg / folder).mkdir(parents=True, exist_ok=True)
        (pkg / folder / "__init__.py").touch()
    for name in UTILS:
        shutil.copy(waymo_src / "utils" / name, pkg / "waymo_open_dataset" / "utils" / name)
    shutil.copy(openpcdet_root / "pcdet/datasets/waymo/waymo_utils.py", pkg / "pcdet/datasets/waymo")
    (pkg / "pcdet/utils/common_utils.py").write_text(_drop_info_with_name_source(openpcdet_root))
    return pkg


def run_openpcdet(raw: Path, out: Path, work: Path, paths: Dict[str, str]) -> Dict[str, float]:
    """OpenPCDet's converter on every segment of `raw` at one thread; its frames and timings."""
    tree = openpcdet_tree(work, paths["WAYMO_TF_PYTHON"], Path(paths["OPENPCDET_ROOT"]), Path(paths["WAYMO_OD_ROOT"]))
    env = dict(os.environ, CUDA_VISIBLE_DEVICES="-1", TF_CPP_MIN_LOG_LEVEL="2", OMP_NUM_THREADS="1",
               TF_NUM_INTRAOP_THREADS="1", TF_NUM_INTEROP_THREADS="1")
    done = subprocess.run([paths["WAYMO_TF_PYTHON"], "-c", ORACLE_DRIVER, str(tree), str(raw), str(out)],
                          check=True, env=env, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def run_ours(raw: Path, out: Path, numpy_crc: bool = False) -> Dict[str, float]:
    """Our converter on every segment of `raw`, in this process (started at one thread); `numpy_crc`: with the
    record checksums in numpy instead of google-crc32c."""
    from pcdet_trail.datasets.waymo.raw import crc32c

    names = sorted(p.stem for p in raw.glob("*.tfrecord"))
    saved = crc32c._GOOGLE_VALUE
    crc32c._GOOGLE_VALUE = None if numpy_crc else saved
    try:
        wall, cpu = time.perf_counter(), time.process_time()
        convert.convert_raw_data(raw, out, names, progress=False)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    finally:
        crc32c._GOOGLE_VALUE = saved
    frames = sum(len(list((out / n).glob("*.npy"))) for n in names)
    return {"frames": frames, "wall_s": wall, "cpu_s": cpu}


def compare_outputs(ours: Path, theirs: Path) -> str:
    """A line on how the two outputs agree: pkl bytes and the largest xyz / other-column difference."""
    sequences = sorted(p.name for p in theirs.iterdir() if p.is_dir())
    if sequences != sorted(p.name for p in ours.iterdir() if p.is_dir()):
        return "outputs differ: other segment folders"
    same_pkl, xyz, rest = True, 0.0, 0.0
    for seq in sequences:
        same_pkl &= (ours / seq / f"{seq}.pkl").read_bytes() == (theirs / seq / f"{seq}.pkl").read_bytes()
        for npy in sorted((theirs / seq).glob("*.npy")):
            a, b = np.load(ours / seq / npy.name), np.load(npy)
            if a.shape != b.shape:
                return f"outputs differ: {seq}/{npy.name} has {a.shape} points here, {b.shape} in OpenPCDet's"
            xyz = max(xyz, float(np.abs(a[:, :3] - b[:, :3]).max(initial=0)))
            rest = max(rest, float(np.abs(a[:, 3:] - b[:, 3:]).max(initial=0)))
    return (f"pkl files {'byte-identical' if same_pkl else 'DIFFERENT'}; points: max |dxyz| {xyz:.2g} m, "
            f"max |d(intensity, elongation, NLZ)| {rest:.2g}")


def _row(name: str, r: Optional[Dict[str, float]], why: str = "") -> str:
    if r is None:
        return f"| {name} | not run: {why} | | | |"
    return (f"| {name} | {r['frames']} | {r['frames'] / r['cpu_s']:.2f} | {r['frames'] / r['wall_s']:.2f} | "
            f"{1000 * r['cpu_s'] / r['frames']:.0f} |")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--segments", type=int, default=2)
    p.add_argument("--frames", type=int, default=4, help="frames per segment")
    p.add_argument("--azimuth_steps", type=int, default=2650, help="TOP range-image width (Waymo's: 2650)")
    p.add_argument("--seed", type=int, default=11)
    p.add_argument("--out", default=None, help="working folder (default: a temporary one, removed afterwards)")
    p.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = p.parse_args(argv)
    if os.environ.get("OMP_NUM_THREADS") != "1":  # numpy / torch pools are sized at import: rerun pinned
        env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
        return subprocess.call([sys.executable, __file__, *(argv if argv is not None else sys.argv[1:])], env=env)
    work = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench_waymo_convert_"))
    try:
        data = work / "data"
        if not (data / "raw_data").is_dir():
            waymo_raw_writer.write_dataset(data, args.segments * args.frames, seed=args.seed,
                                           frames_per_sequence=args.frames, azimuth_steps=args.azimuth_steps,
                                           log=lambda *_: None)
        raw = data / "raw_data"
        for folder in ("ours", "ours_numpy_crc", "openpcdet", "oracle"):
            shutil.rmtree(work / folder, ignore_errors=True)
        from pcdet_trail.datasets.waymo.raw import crc32c

        ours_numpy = run_ours(raw, work / "ours_numpy_crc", numpy_crc=True)
        ours = run_ours(raw, work / "ours") if crc32c.BACKEND != "numpy" else None
        paths, theirs, why = oracle_paths(), None, "set " + ", ".join(ORACLE_ENV)
        if paths is not None:
            theirs = run_openpcdet(raw, work / "openpcdet", work / "oracle", paths)
        size = sum(f.stat().st_size for f in raw.glob("*.tfrecord")) / 1e6
        print(f"{args.segments} simulated segments x {args.frames} frames, TOP range image 64 x {args.azimuth_steps}, "
              f"{size:.0f} MB of .tfrecord; one thread each")
        if theirs is not None:
            print(compare_outputs(work / "ours", work / "openpcdet"))
        print("\n| converter | frames | frames / s / core (CPU time) | frames / s (wall) | CPU ms / frame |")
        print("|---|---:|---:|---:|---:|")
        print(_row("ours, CRC-32C in numpy", ours_numpy))
        print(_row("ours, CRC-32C by google-crc32c (the default when installed)", ours,
                   "google-crc32c is not installed (the [fast] extra)"))
        print(_row("OpenPCDet waymo_utils + TensorFlow", theirs, why))
        best = ours or ours_numpy
        if ours is not None:
            ratio = (ours["frames"] / ours["cpu_s"]) / (ours_numpy["frames"] / ours_numpy["cpu_s"])
            print(f"\ngoogle-crc32c / numpy CRC-32C, frames per core-second: {ratio:.2f}x")
        if theirs is not None:
            ratio = (best["frames"] / best["cpu_s"]) / (theirs["frames"] / theirs["cpu_s"])
            print(f"ours / OpenPCDet, frames per core-second: {ratio:.2f}x")
        if args.json:
            Path(args.json).write_text(json.dumps({"ours": ours, "ours_numpy_crc": ours_numpy, "openpcdet": theirs},
                                                  indent=1))
    finally:
        if not args.out:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
