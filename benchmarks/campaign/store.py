"""The results store: one small JSON per finished run, `benchmarks/results/<protocol>/<run id>.json`.

A run's file is written once, when the run has finished and been evaluated (temp file, then rename), and is
meant to be committed as it lands: the campaign skips every run whose file exists, so a campaign stopped on one
machine resumes on another without losing a finished run, and every table is rebuilt from these files alone.
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Dict, List, Optional

from benchmarks.campaign.plan import RunSpec

REPO = Path(__file__).resolve().parents[2]
DEFAULT_RESULTS = REPO / "benchmarks" / "results"
SCHEMA = 1
REQUIRED = ("schema", "run_id", "protocol", "init", "ratio", "subset_seed", "nuisance_seed", "metrics", "command",
            "cfg_sha256", "cpu", "torch", "wall_s")


class ResultStore:
    def __init__(self, root: Path = DEFAULT_RESULTS):
        self.root = Path(root)

    def path(self, spec: RunSpec) -> Path:
        return self.root / spec.protocol / f"{spec.run_id}.json"

    def has(self, spec: RunSpec) -> bool:
        return self.path(spec).is_file()

    def write(self, spec: RunSpec, record: Dict) -> Path:
        missing = [k for k in REQUIRED if k not in record]
        if missing:
            raise ValueError(f"result of {spec.run_id}: missing {', '.join(missing)}")
        path = self.path(spec)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=str(path.parent), prefix=path.name + ".", suffix=".tmp")
        try:
            with os.fdopen(fd, "w") as f:
                json.dump(record, f, indent=1, sort_keys=True)
                f.write("\n")
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.remove(tmp)
            raise
        return path

    def load(self, spec: RunSpec) -> Optional[Dict]:
        return read_record(self.path(spec)) if self.has(spec) else None

    def records(self, protocol: Optional[str] = None) -> List[Dict]:
        """Every result file (of `protocol`), sorted by run id; a malformed one is a clear error naming it."""
        folders = [self.root / protocol] if protocol else sorted(p for p in self.root.glob("*") if p.is_dir())
        return [read_record(p) for folder in folders for p in sorted(folder.glob("*.json"))]


def read_record(path: Path) -> Dict:
    try:
        record = json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:
        raise SystemExit(f"campaign: error: result file {path} is unreadable ({err}); delete it to rerun its run")
    missing = [k for k in REQUIRED if k not in record]
    if missing:
        raise SystemExit(f"campaign: error: result file {path} lacks {', '.join(missing)} (schema {SCHEMA} "
                         f"expected); delete it to rerun its run")
    return record


def spec_of(record: Dict) -> RunSpec:
    return RunSpec(record["protocol"], record["init"], float(record["ratio"]), int(record["subset_seed"]),
                   int(record["nuisance_seed"]))
