"""The label-efficiency campaign: named protocols, run plans, one run, a results store, reports.

One job per file:
    protocols.py  the protocols by name (v1: the 2026-12 benchmark; v2: larger sets, the weight average)
    plan.py       which runs a plan holds (noise decomposition, controls, the main table) and their ids
    inits.py      the initialisations a fine-tuning starts from (scratch, the controls, pre-trained backbones)
    runner.py     one run: data, init, `scripts/train.py`, its evaluations, its result file
    store.py      the results folder: one small JSON per finished run, committed as it lands
    stats.py      means, paired differences, 95 % intervals, the val-frame bootstrap
    report.py     the tables (markdown) and plots, rebuilt from the result files alone
    __main__.py   `python -m benchmarks.campaign {run,report,list}`
"""
