"""Command-line tools beside OpenPCDet's scripts: `python -m pcdet_trail.tools.probe` (linear probes of frozen
BEV features) and `python -m pcdet_trail.tools.export_pretrained` (a pre-training checkpoint cut to the weights a
detector loads, xz-compressed, with a model-zoo card)."""
