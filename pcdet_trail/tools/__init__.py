"""Command-line tools beside OpenPCDet's scripts: `python -m pcdet_trail.tools.probe` (linear probes of frozen
BEV features)."""
