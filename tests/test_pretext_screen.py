"""benchmarks/pretext_screen.py --report: rows from the result files alone, today's health criteria re-checked on the
stored measures (a TraIL-only solution fails), a peer method's row without TraIL health."""
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks import pretext_screen  # noqa: E402


def _record(name, measures, verdict):
    probe = {"Car_ap": 0.5, "Pedestrian_ap": 0.1, "heading_r2": 0.0, "offset_r2": 0.4}
    return {"setting": name, "steps": 200, "health": {"verdict": verdict, "measures": measures}, "probe": probe,
            "probe_random_init": {"Car_ap": 0.36}, "probe_supervised": {"Car_ap": 0.86}, "wall_s": 300.0}


def test_report_rechecks_health_and_lists_peers(tmp_path):
    geometry_only = [{"step": s, "ipd_acc": 95.0, "ipd_acc_geometry_permuted": 1.0, "ipd_acc_features_permuted": 94.0}
                     for s in range(120, 201, 20)] + [{"step": 20, "ipd_acc": 10.0, "ipd_acc_geometry_permuted": 1.0,
                                                       "ipd_acc_features_permuted": 9.0}]
    stale = {"passed": True, "final_ipd_acc": 95.0, "geometry_gap": 94.0, "features_gap": 1.0,
             "early_max_ipd_acc": 10.0}  # the verdict written before `backbone_used` existed
    (tmp_path / "shared_i200.json").write_text(json.dumps(_record("shared", geometry_only, stale)))
    (tmp_path / "pointcontrast_i200.json").write_text(json.dumps(_record("pointcontrast", [], None)))
    table = pretext_screen.report(tmp_path).splitlines()
    header_cells = table[0].count("|")
    rows = {line.split("|")[1].strip(): line for line in table[2:]}
    assert " failed " in rows["shared"] and " passed " not in rows["shared"]
    assert rows["pointcontrast"].count("—") == 5 and all(line.count("|") == header_cells for line in table)
    assert set(pretext_screen.PEER_CFGS) <= set(pretext_screen.SETTINGS)
    assert all((REPO / cfg).is_file() for cfg in pretext_screen.PEER_CFGS.values())


def _final_cfg(*sets):
    from benchmarks.campaign.runner import cfg_sha256

    return cfg_sha256(["--cfg_file", pretext_screen.PRETRAIN_CFG, "--set", "DATA_CONFIG.DATA_PATH", "data", *sets])


def test_settings_keep_their_meaning_when_the_shipped_cfg_moves_on():
    """A screened setting is SCREEN_BASE + its overrides, not whatever the shipped cfg holds today: the screen's
    `mild_scene_bn` is the shipped tiny cfg, its `pc_scene_bn` the campaign's `trail_pc_views`, and the plain
    settings run the shift-only views with the unscaled, unstandardised TraIL they were measured with."""
    from benchmarks.label_efficiency import VARIANTS

    screened = {name: _final_cfg(*pretext_screen.SCREEN_BASE, *pretext_screen.SETTINGS[name])
                for name in ("mild_scene_bn", "pc_scene_bn", "rank")}
    assert screened["mild_scene_bn"] == _final_cfg()
    assert screened["pc_scene_bn"] == _final_cfg(*VARIANTS["trail_pc_views"])
    shift_only = ["DATA_CONFIG.TRAIL_VIEWS.VIEW_AUG.FLIP_X", "False", "DATA_CONFIG.TRAIL_VIEWS.VIEW_AUG.FLIP_Y", "False",
                  "DATA_CONFIG.TRAIL_VIEWS.VIEW_AUG.ROT_RANGE", "0,0", "DATA_CONFIG.TRAIL_VIEWS.VIEW_AUG.SCALE_RANGE",
                  "1,1", "DATA_CONFIG.TRAIL_VIEWS.VIEW_AUG.TRANSLATE_STD", "2.0,2.0,0.2",
                  "MODEL.TRAIL.DESCRIPTOR.BALL_SCALE", "view", "MODEL.TRAIL.DESCRIPTOR.EMBED", "none",
                  "MODEL.TRAIL.DESCRIPTOR.ROWS", "rank"]
    assert screened["rank"] == _final_cfg(*shift_only)
    assert len(set(screened.values())) == 3


def test_peer_variants_run_their_methods_cfg_with_their_overrides():
    """Occupancy-MAE's screen variants: the method's own cfg, their --set keys exist there, no TraIL health."""
    from easydict import EasyDict

    from pcdet_trail.config import cfg_from_list, cfg_from_yaml_file

    for name, (method, sets) in pretext_screen.PEER_VARIANTS.items():
        assert pretext_screen.peer_of(name) == method and pretext_screen.SETTINGS[name] == sets
        cfg = cfg_from_list(sets, cfg_from_yaml_file(str(REPO / pretext_screen.cfg_of(name)), EasyDict()))
        assert cfg.MODEL.NAME == "OccupancyMAEPretrain"
        assert float(cfg.MODEL.OCCUPANCY_MAE.POS_WEIGHT) == float(sets[sets.index("MODEL.OCCUPANCY_MAE.POS_WEIGHT") + 1])
    assert pretext_screen.peer_of("mild_scene_bn") is None and pretext_screen.cfg_of("rank") == pretext_screen.PRETRAIN_CFG
