"""The training engine (OpenPCDet's `tools/train_utils` and `tools/eval_utils`): optimizers and schedules,
the training loop with checkpoints and resume, evaluation, torch.distributed glue, TensorBoard scalars and
PNG figures. `scripts/train.py`, `scripts/test.py` and `scripts/demo.py` are thin wrappers over
`train_runner.main`, `test_runner.main` and `demo.main`.
"""
from pcdet_trail.engine.eval_utils import eval_one_epoch, eval_single_ckpt, repeat_eval_ckpt
from pcdet_trail.engine.optimization import OneCycle, OptimWrapper, build_optimizer, build_scheduler
from pcdet_trail.engine.train_utils import NonFiniteLossError, TrainSettings, train_model, train_one_epoch

__all__ = [
    "NonFiniteLossError", "OneCycle", "OptimWrapper", "build_optimizer", "build_scheduler", "eval_one_epoch",
    "eval_single_ckpt", "repeat_eval_ckpt", "TrainSettings", "train_model", "train_one_epoch",
]
