"""`TrailPretrain` on OpenPCDet's module builders: a class factory over its `Detector3DTemplate`.

The project's `TrailPretrain` (`pcdet_trail/models/detectors/trail_pretrain.py`) builds its backbone chain with
`self.build_networks()` and then reads only the batch_dict contract (`spatial_features_2d` and its stride, or
`point_features` / `point_coords`; `points`, `trail_centers`). Under OpenPCDet the chain must be OpenPCDet's own
modules (its spconv, its ops), so the class made here takes `build_networks`, every `build_<module>` and the
checkpoint methods from OpenPCDet's `pcdet/models/detectors/detector3d_template.py` (which look modules up in
OpenPCDet's registries `backbones_3d.__all__`, ...), and everything TraIL-specific from `TrailPretrain`.
A checkpoint it writes has OpenPCDet's module names and OpenPCDet's weight layout, so `--pretrained_model` of
OpenPCDet's `tools/train.py` takes its backbone keys unchanged.
"""
from __future__ import annotations

from pcdet_trail.models.detectors.trail_pretrain import TrailPretrain

# methods of OpenPCDet's Detector3DTemplate that the plugin class takes over (build + load)
TEMPLATE_METHODS = (
    "build_networks", "build_vfe", "build_backbone_3d", "build_map_to_bev_module", "build_backbone_2d",
    "build_pfe", "build_dense_head", "build_point_head", "build_roi_head",
    "_load_state_dict", "load_params_from_file", "load_params_with_optimizer", "update_global_step",
)


def trail_pretrain_class(template: type) -> type:
    """A `TrailPretrain` subclass whose module chain and checkpoint loading are those of `template`
    (OpenPCDet's `Detector3DTemplate`)."""
    missing = [name for name in ("build_networks", "build_vfe", "build_backbone_3d") if not hasattr(template, name)]
    if missing:
        raise TypeError(f"{template!r} is not OpenPCDet's Detector3DTemplate (no {', '.join(missing)})")
    attrs = {name: getattr(template, name) for name in TEMPLATE_METHODS if hasattr(template, name)}
    attrs["__module__"] = __name__
    attrs["__doc__"] = (f"TrailPretrain with the module builders of {template.__module__}.{template.__qualname__}")
    attrs["openpcdet_template"] = template
    cls = type("TrailPretrain", (TrailPretrain,), attrs)
    globals()["TrailPretrain"] = cls  # importable by name (pickling, DDP spawn)
    return cls
