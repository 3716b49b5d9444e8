"""torchrun worker for the distributed test: scripts/train.py's flow, then each rank dumps its parameters."""
import os
import sys
from pathlib import Path

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import engine_tiny_plugin  # noqa: E402,F401

from pcdet_trail.engine import cli, train_runner  # noqa: E402
from pcdet_trail.engine.dist import unwrap_model  # noqa: E402


def main():
    args, cfg = cli.parse_config(cli.train_parser())
    result = train_runner.main(args, cfg)
    state = {k: v.detach().cpu() for k, v in unwrap_model(result["model"]).state_dict().items()}
    dump = Path(os.environ["ENGINE_TEST_DUMP"])
    dump.mkdir(parents=True, exist_ok=True)
    torch.save({"state": state, "eval": result["eval"], "it": result["accumulated_iter"]},
               dump / f"rank{cfg.LOCAL_RANK}.pt")


if __name__ == "__main__":
    sys.exit(cli.run_guarded(main, "engine_dist_worker.py"))
