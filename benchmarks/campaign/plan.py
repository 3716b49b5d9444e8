"""Which runs a plan holds. A run is (protocol, init, label ratio, subset seed, nuisance seed):

* the subset seed picks the labelled frames (`DATA_CONFIG.LABEL_RATIO_SEED`);
* the nuisance seed seeds python / numpy / torch before `scripts/train.py` builds anything (`--seed`): the
  head's initialisation, the data order and the augmentation draws.

Plans (`PLANS`):
* `noise`: scratch at 20 %, the subset fixed (0) with nuisance seeds 0..n-1, and the nuisance seed fixed (0) with
  subset seeds 1..n-1: the two parts of the seed spread, separately;
* `controls`: scratch, the positive control (a backbone trained with labels) and the negative control (a
  re-seeded random init) at 20 %, seeds k = (subset k, nuisance k);
* `instrument`: both of the above, seed by seed (seed k: the controls at (k, k), then scratch at (0, k) and
  (k, 0)), so a campaign stopped at any point holds comparable pieces of each;
* `schedule`: scratch at 20 %, seeds k = (k, k) (run it under protocol v2_s200 / v2 / v2_s800: the curve);
* `main`: every init of `--inits` at every ratio of `--ratios`, seeds k = (subset k, nuisance k).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, List, Sequence

INITS = ("scratch", "supervised", "random_reseed", "trail", "trail_pc_views", "proposalcontrast", "pointcontrast",
         "depthcontrast", "occupancy_mae", "trail_3d", "trail_2d", "scratch_jitter", "trail_renorm",
         "trail_lr3e4")
CONTROL_INITS = ("scratch", "supervised", "random_reseed")


@dataclass(frozen=True, order=True)
class RunSpec:
    protocol: str
    init: str
    ratio: float
    subset_seed: int
    nuisance_seed: int

    @property
    def run_id(self) -> str:
        return (f"second_{self.init}_r{round(self.ratio * 100)}_sub{self.subset_seed}_nui{self.nuisance_seed}")


def noise_plan(protocol: str, n: int) -> List[RunSpec]:
    runs = [RunSpec(protocol, "scratch", 0.2, 0, k) for k in range(n)]
    return runs + [RunSpec(protocol, "scratch", 0.2, k, 0) for k in range(1, n)]


def paired_plan(protocol: str, inits: Iterable[str], ratios: Sequence[float], seeds: Sequence[int]) -> List[RunSpec]:
    """Seed-major (a campaign stopped half-way has whole seeds): every init and ratio at (subset k, nuisance k)."""
    return [RunSpec(protocol, init, ratio, k, k) for k in seeds for ratio in ratios for init in inits]


def build_plan(name: str, protocol: str, seeds: Sequence[int], inits: Sequence[str] = CONTROL_INITS,
               ratios: Sequence[float] = (0.2,)) -> List[RunSpec]:
    unknown = sorted(set(inits) - set(INITS))
    if unknown:
        raise SystemExit(f"campaign: error: unknown init(s) {', '.join(unknown)}; expected some of {', '.join(INITS)}")
    if name == "noise":
        return noise_plan(protocol, max(seeds) + 1)
    if name == "controls":
        return paired_plan(protocol, CONTROL_INITS, (0.2,), seeds)
    if name == "instrument":
        runs: List[RunSpec] = []
        for k in seeds:
            for spec in paired_plan(protocol, CONTROL_INITS, (0.2,), [k]) + [
                    RunSpec(protocol, "scratch", 0.2, 0, k), RunSpec(protocol, "scratch", 0.2, k, 0)]:
                if spec not in runs:
                    runs.append(spec)
        return runs
    if name == "schedule":
        return paired_plan(protocol, ("scratch",), (0.2,), seeds)
    if name == "main":
        return paired_plan(protocol, inits, ratios, seeds)
    raise SystemExit(f"campaign: error: unknown plan '{name}'; expected one of {', '.join(PLANS)}")


PLANS = ("noise", "controls", "instrument", "schedule", "main")
