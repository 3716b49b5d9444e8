"""The user docs stay true: docs/cfg_reference.md documents every cfg key of cfgs/ beyond OpenPCDet's, and every
file / function / cfg file named in docs/cfg_reference.md and docs/trail_method.md exists.

Key trees: a yaml file is flattened to dotted paths (`MODEL.TRAIL.DESCRIPTOR.K`); an entry of a list of dicts
is named by its `NAME` (`DATA_CONFIG.DATA_PROCESSOR[transform_points_to_voxels].VOXEL_SIZE`, `[]` without one);
a file under `dataset_configs/` is the body of `DATA_CONFIG` (where `_BASE_CONFIG_` puts it); `_BASE_CONFIG_`
itself is not a key. OpenPCDet's keys are those of its own cfg files, stored in
tests/data/reference/openpcdet_cfg_keys.txt (a fresh clone has no OpenPCDet checkout); when the source files
are here (/work/shared/reference/openpcdet_cfgs beside the clone, OpenPCDet's custom_dataset.yaml under
$OPENPCDET_ROOT or ../openpcdet), the stored list is checked against them.

    python tests/test_docs_cfg_reference.py            # print the project keys that the reference lacks
    python tests/test_docs_cfg_reference.py --write    # regenerate the stored OpenPCDet key list
"""
from __future__ import annotations

import importlib
import os
import re
import sys
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Set

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs"
CFG_REFERENCE = DOCS / "cfg_reference.md"
TRAIL_METHOD = DOCS / "trail_method.md"
KEY_LIST = REPO / "tests" / "data" / "reference" / "openpcdet_cfg_keys.txt"
# OpenPCDet 0.6.0 @8cacccec tools/cfgs/ files whose keys count as OpenPCDet's (the project ships copies of them)
REFERENCE_FILES = ["dataset_configs/kitti_dataset.yaml", "dataset_configs/waymo_dataset.yaml",
                   "dataset_configs/custom_dataset.yaml", "kitti_models/second.yaml", "kitti_models/pointrcnn.yaml",
                   "kitti_models/pv_rcnn.yaml", "waymo_models/second.yaml", "waymo_models/pv_rcnn.yaml",
                   "waymo_models/centerpoint.yaml", "waymo_models/centerpoint_without_resnet.yaml",
                   "kitti_models/PartA2.yaml", "kitti_models/PartA2_free.yaml", "waymo_models/PartA2.yaml",
                   "kitti_models/voxel_rcnn_car.yaml", "waymo_models/pv_rcnn_with_centerhead_rpn.yaml",
                   "waymo_models/voxel_rcnn_with_centerhead_dyn_voxel.yaml"]

FILE_REF = re.compile(r"`((?:pcdet_trail|scripts|benchmarks|tests)/[\w./-]+\.(?:py|sh))(?:::([\w.]+))?`")
CFG_FILE_REF = re.compile(r"`(cfgs/[\w./-]+\.yaml)`")
DOC_KEY = re.compile(r"`((?:DATA_CONFIG|MODEL|OPTIMIZATION)(?:\.[A-Za-z_][\w]*|\[[\w]*\])+)`")


# ----------------------------------------------------------------------------------------------- key trees
def key_tree(node: object, prefix: str = "", out: Optional[Set[str]] = None) -> Set[str]:
    """Dotted key paths of a parsed yaml document (see the module docstring for list entries)."""
    out = set() if out is None else out
    if isinstance(node, dict):
        for key, value in node.items():
            if key == "_BASE_CONFIG_":
                continue
            path = f"{prefix}.{key}" if prefix else str(key)
            out.add(path)
            key_tree(value, path, out)
    elif isinstance(node, list):
        for item in node:
            if isinstance(item, dict):
                key_tree(item, f"{prefix}[{item.get('NAME', '')}]", out)
    return out


def file_keys(path: Path, rel: str) -> Set[str]:
    """Key tree of one cfg file; `rel` is its path below cfgs/ (dataset configs are DATA_CONFIG bodies)."""
    doc = yaml.safe_load(path.read_text()) or {}
    return key_tree(doc, "DATA_CONFIG" if rel.startswith("dataset_configs/") else "")


def project_keys() -> Dict[str, Set[str]]:
    """{key: cfg files (relative to cfgs/) that have it} over every yaml file of the project's cfgs/."""
    out: Dict[str, Set[str]] = {}
    for path in sorted((REPO / "cfgs").rglob("*.yaml")):
        rel = path.relative_to(REPO / "cfgs").as_posix()
        for key in file_keys(path, rel):
            out.setdefault(key, set()).add(rel)
    return out


def reference_sources() -> Dict[str, Path]:
    """{rel: OpenPCDet's file} for the reference files found on this machine (all, some or none of them)."""
    shared = REPO.parent / "shared" / "reference" / "openpcdet_cfgs"
    roots = [Path(os.environ["OPENPCDET_ROOT"]) / "tools" / "cfgs"] if os.environ.get("OPENPCDET_ROOT") else []
    roots += [shared, REPO.parent / "openpcdet" / "tools" / "cfgs"]
    found = {}
    for rel in REFERENCE_FILES:
        hits = [root / rel for root in roots if (root / rel).is_file()]
        if hits:
            found[rel] = hits[0]
    return found


def reference_keys_from(sources: Dict[str, Path]) -> Set[str]:
    keys: Set[str] = set()
    for rel, path in sources.items():
        keys |= file_keys(path, rel)
    return keys


def stored_reference_keys() -> Set[str]:
    lines = KEY_LIST.read_text().splitlines()
    return {line.strip() for line in lines if line.strip() and not line.startswith("#")}


def write_reference_keys(keys: Iterable[str]) -> None:
    header = ["# Cfg key paths of OpenPCDet 0.6.0 @8cacccec's own cfg files (tools/cfgs/), one per line; generated by",
              "# `python tests/test_docs_cfg_reference.py --write` from: " + ", ".join(REFERENCE_FILES) + ".",
              "# Paths as tests/test_docs_cfg_reference.py::key_tree writes them (list entries named by NAME,",
              "# dataset_configs/ files under DATA_CONFIG)."]
    KEY_LIST.write_text("\n".join(header + sorted(keys)) + "\n")


def extra_keys() -> Dict[str, Set[str]]:
    """Project keys that OpenPCDet's cfg files lack: {key: cfg files}."""
    reference = stored_reference_keys()
    return {key: files for key, files in project_keys().items() if key not in reference}


# ----------------------------------------------------------------------------------------------- docs
def documented_keys(text: str) -> Set[str]:
    """Keys in backticks in the first cell of a markdown table row (`| `KEY` | ...`)."""
    keys = set()
    for line in text.splitlines():
        cells = line.split("|")
        if line.lstrip().startswith("|") and len(cells) > 2:
            keys |= set(DOC_KEY.findall(cells[1]))
    return keys


def is_documented(key: str, documented: Set[str]) -> bool:
    """Documented itself, or a block (dict) whose keys are documented below it."""
    return key in documented or any(d.startswith(key + ".") or d.startswith(key + "[") for d in documented)


def resolve_reference(path: str, attr: Optional[str]) -> Optional[str]:
    """None when `path` exists and (for a python module) `attr` (dotted) is one of its attributes, else why not."""
    if not (REPO / path).is_file():
        return f"{path}: no such file"
    if attr is None:
        return None
    if not path.startswith("pcdet_trail/"):
        return f"{path}::{attr}: only pcdet_trail modules can name a function"
    name = path[:-3].replace("/", ".")
    module = importlib.import_module(name[: -len(".__init__")] if name.endswith(".__init__") else name)
    target: object = module
    for part in attr.split("."):
        if not hasattr(target, part):
            return f"{path}::{attr}: {part!r} not found"
        target = getattr(target, part)
    return None


def code_references(text: str) -> List[tuple]:
    return sorted(set(FILE_REF.findall(text)))


# ----------------------------------------------------------------------------------------------- tests
def test_stored_openpcdet_keys_match_openpcdet_files():
    """Equal to the keys of OpenPCDet's files when all are here; when only some are (e.g. the shared reference
    copies without the Part-A2 cfgs), the stored list holds every key of those."""
    sources = reference_sources()
    if not sources:
        pytest.skip("OpenPCDet's cfg files are not on this machine; the stored key list is used as it is")
    stale = "tests/data/reference/openpcdet_cfg_keys.txt is stale: run python tests/test_docs_cfg_reference.py --write"
    if len(sources) == len(REFERENCE_FILES):
        assert stored_reference_keys() == reference_keys_from(sources), stale
    else:
        assert reference_keys_from(sources) <= stored_reference_keys(), stale


def test_key_tree_names_list_entries_and_dataset_bodies(tmp_path):
    doc = {"_BASE_CONFIG_": "x.yaml", "A": {"B": 1, "L": [{"NAME": "n1", "C": 2}, {"D": 3}, 4]}}
    assert key_tree(doc) == {"A", "A.B", "A.L", "A.L[n1].NAME", "A.L[n1].C", "A.L[].D"}
    path = tmp_path / "d.yaml"
    path.write_text("POINT_CLOUD_RANGE: [0, 1]\n")
    assert file_keys(path, "dataset_configs/d.yaml") == {"DATA_CONFIG.POINT_CLOUD_RANGE"}
    assert file_keys(path, "kitti_models/d.yaml") == {"POINT_CLOUD_RANGE"}


def test_project_cfgs_have_extra_keys_to_document():
    extras = extra_keys()
    # the checker sees the TraIL-Det keys (if it saw none, the test below would pass vacuously)
    assert "MODEL.TRAIL.DESCRIPTOR.K" in extras and "DATA_CONFIG.TRAIL_VIEWS.NUM_PROPOSALS" in extras
    assert "MODEL.NAME" not in extras and "OPTIMIZATION.LR" not in extras


def test_every_project_cfg_key_is_documented():
    documented = documented_keys(CFG_REFERENCE.read_text())
    missing = {key: sorted(files) for key, files in extra_keys().items() if not is_documented(key, documented)}
    assert not missing, ("cfg keys beyond OpenPCDet's that docs/cfg_reference.md does not document (add a table "
                         "row `| `KEY` | ...`): " + "; ".join(f"{k} ({', '.join(v)})" for k, v in sorted(missing.items())))


def test_documented_trail_keys_are_read_by_the_code():
    """No stale rows: the last name of every documented key occurs in the package source."""
    source = "\n".join(p.read_text() for p in (REPO / "pcdet_trail").rglob("*.py"))
    stale = []
    for key in documented_keys(CFG_REFERENCE.read_text()):
        last = re.split(r"[.\[\]]", key.rstrip("]"))[-1]
        if last and not re.search(rf"\b{re.escape(last)}\b", source):
            stale.append(key)
    assert not stale, f"docs/cfg_reference.md documents keys no code reads: {sorted(stale)}"


def test_keys_named_in_the_method_doc_are_in_the_reference():
    """Every cfg key docs/trail_method.md names is OpenPCDet's or documented in docs/cfg_reference.md."""
    reference = CFG_REFERENCE.read_text()
    documented = documented_keys(reference)
    named = set(DOC_KEY.findall(TRAIL_METHOD.read_text()))
    openpcdet = stored_reference_keys()
    unknown = sorted(k for k in named if not is_documented(k, documented) and k not in openpcdet)
    assert not unknown, f"docs/trail_method.md names cfg keys that are neither OpenPCDet's nor in docs/cfg_reference.md: {unknown}"


def test_files_and_functions_named_in_the_docs_exist():
    problems = []
    for doc in (TRAIL_METHOD, CFG_REFERENCE):
        text = doc.read_text()
        refs = code_references(text)
        assert refs, f"{doc.name} names no file"
        for path, attr in refs:
            why = resolve_reference(path, attr or None)
            if why:
                problems.append(f"{doc.name}: {why}")
        for cfg_file in sorted(set(CFG_FILE_REF.findall(text))):
            if not (REPO / cfg_file).is_file():
                problems.append(f"{doc.name}: {cfg_file}: no such cfg file")
    assert not problems, "; ".join(problems)


def test_method_doc_maps_the_papers_parts():
    text = TRAIL_METHOD.read_text()
    for attr in ("trail_descriptor", "resize_trail", "ring_index", "ransac_ground_mask", "bev_farthest_point_sample",
                 "group_proposals", "make_paired_views", "TrailMAELayer", "ipd_loss", "ics_loss", "sinkhorn",
                 "DSLoss", "adapt_input_channels"):
        assert re.search(rf"::{attr}[`.]", text), f"docs/trail_method.md does not name {attr}"


def test_readme_links_the_docs():
    readme = (REPO / "README.md").read_text()
    for target in ("docs/cfg_reference.md", "docs/trail_method.md", "docs/batch_dict.md", "benchmarks/README.md"):
        assert f"({target})" in readme, f"README.md does not link {target}"
        assert (REPO / target).is_file(), target


if __name__ == "__main__":
    if "--write" in sys.argv[1:]:
        found = reference_sources()
        if len(found) != len(REFERENCE_FILES):
            sys.exit("OpenPCDet's cfg files not all found (set OPENPCDET_ROOT to an OpenPCDet checkout): missing "
                     + ", ".join(rel for rel in REFERENCE_FILES if rel not in found))
        write_reference_keys(reference_keys_from(found))
        print(f"wrote {KEY_LIST}")
    for name, files in sorted(extra_keys().items()):
        print(f"{name}    ({', '.join(sorted(files))})")
