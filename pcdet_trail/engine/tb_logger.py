"""Training scalars: TensorBoard when the `tensorboard` package is installed, a JSON-lines log otherwise.

`create_summary_writer(log_dir)` returns `torch.utils.tensorboard.SummaryWriter` (event files
`events.out.tfevents.*`) when `tensorboard` is importable (`pip install pcdet-trail[tensorboard]`), else a
`JsonlScalarWriter` with the same `add_scalar` / `flush` / `close` calls, which appends one JSON object per
scalar to `<log_dir>/scalars.jsonl`: `{"tag": "train/loss", "step": 12, "value": 0.75, "wall_time": ...}`.
The tags are the same either way (`train/loss`, `train/<term>`, `meta_data/learning_rate`, eval metrics).

`read_scalars(path)` reads both back as `{tag: [(step, value), ...]}` (event files through tensorboard's own
reader), for the loss-curve plot and the tests.
"""
from __future__ import annotations

import importlib.util
import json
import math
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple, Union

from pcdet_trail.utils.errors import DatasetError, MissingFileError

PathLike = Union[str, Path]
Scalars = Dict[str, List[Tuple[int, float]]]
JSONL_NAME = "scalars.jsonl"
EVENT_GLOB = "events.out.tfevents.*"


def tensorboard_available() -> bool:
    return importlib.util.find_spec("tensorboard") is not None


class JsonlScalarWriter:
    """`SummaryWriter`'s scalar calls writing `<log_dir>/scalars.jsonl` (appended, so a resumed run continues
    the same file; steps are global iterations)."""

    def __init__(self, log_dir: PathLike, flush_secs: float = 10.0):
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.log_dir / JSONL_NAME
        self._file: Optional[Any] = open(self.path, "a", encoding="utf-8")
        self._flush_secs = float(flush_secs)
        self._last_flush = time.time()

    def add_scalar(self, tag: str, scalar_value: float, global_step: Optional[int] = None,
                   walltime: Optional[float] = None) -> None:
        if self._file is None:
            raise ValueError(f"add_scalar('{tag}') on a closed writer ({self.path})")
        value = float(scalar_value.item() if hasattr(scalar_value, "item") else scalar_value)
        record = {"tag": tag, "step": int(global_step or 0), "value": value if math.isfinite(value) else str(value),
                  "wall_time": walltime or time.time()}
        self._file.write(json.dumps(record) + "\n")
        if time.time() - self._last_flush >= self._flush_secs:
            self.flush()

    def flush(self) -> None:
        if self._file is not None:
            self._file.flush()
            self._last_flush = time.time()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> "JsonlScalarWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def create_summary_writer(log_dir: PathLike):
    """torch's `SummaryWriter` when `tensorboard` is installed, else a `JsonlScalarWriter`."""
    if tensorboard_available():
        from torch.utils.tensorboard import SummaryWriter  # imports tensorboard, which is optional

        return SummaryWriter(log_dir=str(log_dir))
    return JsonlScalarWriter(log_dir)


# ---------------------------------------------------------------------------------------------------------
# reading back
# ---------------------------------------------------------------------------------------------------------
def _read_jsonl(path: Path, scalars: Scalars) -> None:
    lines = path.read_text(encoding="utf-8").split("\n")
    for line_no, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
            scalars.setdefault(record["tag"], []).append((int(record["step"]), float(record["value"])))
        except (ValueError, KeyError, TypeError) as err:
            if line_no == len(lines):  # a run killed mid-write leaves a torn last line (no newline yet)
                return
            raise DatasetError(f"scalar log {path}:{line_no}: not a {{tag, step, value}} JSON line ({err})") from None


def _read_event_file(path: Path, scalars: Scalars) -> None:
    if not tensorboard_available():
        raise MissingFileError(f"{path} is a TensorBoard event file; reading it needs the tensorboard package "
                               f"(pip install tensorboard)")
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader  # optional package

    for event in EventFileLoader(str(path)).Load():
        for value in event.summary.value:
            if value.HasField("simple_value"):
                number = value.simple_value
            elif value.HasField("tensor") and (value.tensor.float_val or value.tensor.double_val):
                number = (value.tensor.float_val or value.tensor.double_val)[0]
            else:
                continue
            scalars.setdefault(value.tag, []).append((int(event.step), float(number)))


def scalar_files(path: PathLike) -> List[Path]:
    """`scalars.jsonl` and TensorBoard event files of a log dir (event files by name, i.e. creation time), or
    [path] for a file."""
    path = Path(path)
    if path.is_file():
        return [path]
    return sorted(p for p in [path / JSONL_NAME, *path.glob(EVENT_GLOB)] if p.is_file())


def read_scalars(path: PathLike) -> Scalars:
    """{tag: [(step, value), ...]} from every scalar file under `path` (a log dir or one file)."""
    files = scalar_files(path)
    if not files:
        raise MissingFileError(f"no scalar log ({JSONL_NAME} or TensorBoard {EVENT_GLOB}) in {path}")
    scalars: Scalars = {}
    for file in files:
        if file.name.startswith("events.out.tfevents."):
            _read_event_file(file, scalars)
        else:
            _read_jsonl(file, scalars)
    return scalars
