"""The initialisations a fine-tuning run starts from, each a backbone checkpoint (or none, for scratch).

* `scratch`: nothing loaded; `scripts/train.py --seed N` initialises every module.
* `supervised` (the positive control): SECOND-tiny trained *with* labels on the train half of
  `protocol.pretrain_frames` simulated frames of simulator seed `protocol.pretrain_seed` (the same frames the
  self-supervised pre-trainings see, labels included), `protocol.pretrain_iters` steps, seed 0; its
  `backbone_3d` and `backbone_2d` are kept (the modules a TraIL-Det checkpoint transfers), the head dropped.
* `random_reseed` (the negative control): the same two modules as built by a fresh random initialisation under
  torch seed 1000 + the run's nuisance seed; the run then differs from scratch of the same seeds only in the
  backbone's random init. It must sit at scratch within the noise.
* `trail` / `proposalcontrast`: self-supervised pre-training (`TrailPretrain`, labels never read) of the shipped
  `PRETRAIN_CFG` on the same frames as the positive control, `protocol.pretrain_iters` steps of one scene (two
  views) each, seed 0; `trail_pc_views` is the same cfg with ProposalContrast's per-view flips and any yaw (the
  shipped cfg's views of 2026-12-24 afternoon, whose v2 rows moved there); `proposalcontrast` is the label-
  efficiency driver's variant of the same cfg (descriptor off, ProposalContrast's encoder). Their folder is named by
  the sha256 of the final pre-training cfg (`fingerprint`), so a changed shipped cfg makes a new init instead of
  reusing a stale one, and every result file records the fingerprint its init was made with.
* `pointcontrast` / `depthcontrast` / `occupancy_mae`: the peer methods (`pcdet_trail/peers/`), each its shipped
  CPU-size cfg (`PRETRAIN_CFGS`, `cfgs/peer_models/`) pre-trained exactly as `trail` (same frames, steps, batch,
  seed), fingerprinted the same way.
* `scratch_jitter` (the chaos control): scratch's *own* initial backbone (the same seeded build as scratch at the
  run's nuisance seed) with every weight of `backbone_3d` / `backbone_2d` multiplied by 1 + 1e-6 N(0, 1) (torch seed
  2000 + the nuisance seed; ~8 float32 ulps, BatchNorm buffers untouched). A pair with scratch then differs by a
  rounding-sized nudge only: if it spreads as far as the re-seeded random backbone, the noise is training's
  sensitivity (chaos), which no choice of init can pair away; if it stays near 0, the random draw itself matters.
* `trail_3d` / `trail_2d` (which module carries what the init does): TraIL-Det's `backbone_3d` alone, or its
  `backbone_2d` alone; the other module keeps the run's own random init, which is scratch's at the same seeds
  (the model is built under the run's seed before the checkpoint loads). A pair with scratch then differs in one
  module only. Fingerprinted as their parent init.
* `trail_renorm` (is it the weights' scale?): TraIL-Det's backbone with every conv weight rescaled to its norm in
  scratch's own init at the run's nuisance seed (`renormed_state`). Each of those convs feeds a BatchNorm, so the
  network computes the same function in training; only the optimizer's step relative to the weights changes. A
  TraIL-Det backbone fits the labelled frames slower than scratch (`report.fit_pair_table`): if `trail_renorm`
  fits like scratch, the grown weights are why; if like `trail`, what the features hold is.
* `trail_lr3e4` (is it the collapse?): the shipped cfg pre-trained at a tenth of its LR, where the backbone's
  features keep most of their directions (`health_rank`, the probe's `erank_3d`). Fingerprinted as its own init.
"""
from __future__ import annotations

import json
import math
import threading
from pathlib import Path
from typing import Callable, Dict, List, Optional

from benchmarks.campaign.plan import RunSpec
from benchmarks.campaign.protocols import Protocol

COST_FILE = "cost.json"  # beside an init's checkpoints: what its training cost (`runner.run_logged`)

TRANSFERRED_MODULES = ("backbone_3d", "backbone_2d")
RESEED_OFFSET = 1000
JITTER_OFFSET, JITTER_SCALE = 2000, 1e-6  # scratch_jitter: torch seed offset, relative size of the nudge
PRETRAIN_CFG = "cfgs/trail_models/second_tiny_kitti.yaml"  # the pre-training of detector_cfg's backbone
PRETRAIN_BATCH = 1  # scenes per step (each gives two views)


# an init that transfers part of another: name -> (parent init, the modules it keeps)
PARTIAL_INITS = {"trail_3d": ("trail", ("backbone_3d",)), "trail_2d": ("trail", ("backbone_2d",))}
# an init that is another's backbone with each conv weight rescaled to the norm of scratch's own init at the run's
# nuisance seed: name -> parent init (`renormed`)
RENORMED_INITS = {"trail_renorm": "trail"}


def parent_init(init: str) -> str:
    """The pre-trained init whose training `init` reuses (itself for every other init)."""
    return RENORMED_INITS.get(init) or PARTIAL_INITS.get(init, (init,))[0]


def kept_state(model_state: Dict, modules=TRANSFERRED_MODULES) -> Dict:
    return {k: v for k, v in model_state.items() if k.split(".")[0] in modules}


def write_backbone(model_state: Dict, out: Path, meta: Dict, modules=TRANSFERRED_MODULES) -> Path:
    """An OpenPCDet checkpoint holding only `modules` (what `--pretrained_model` loads)."""
    from pcdet_trail.utils.checkpoint import save_checkpoint
    from pcdet_trail.version import VERSION_TAG

    state = kept_state(model_state, modules)
    if not state:
        raise SystemExit(f"campaign: error: no {' / '.join(modules)} weights for {out}")
    out.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint({"epoch": meta.get("epoch"), "it": meta.get("it"), "model_state": state,
                     "version": VERSION_TAG}, out.with_suffix(""))
    return out


def supervised_train_args(protocol: Protocol, data: Path, out_dir: Path) -> List[str]:
    """scripts/train.py arguments of the positive control's labelled training."""
    train_frames = protocol.pretrain_frames // 2
    epochs = max(1, math.ceil(protocol.pretrain_iters / math.ceil(train_frames / protocol.batch)))
    return ["--cfg_file", protocol.detector_cfg, "--output_dir", str(out_dir), "--epochs", str(epochs),
            "--batch_size", str(protocol.batch), "--workers", "0", "--max_ckpt_save_num", "1",
            "--logger_iter_interval", "50", "--set", "DATA_CONFIG.DATA_PATH", str(data)]


def pretrain_sets(init: str) -> List[str]:
    """`--set` overrides of the init's pre-training cfg (`PRETRAIN_CFGS`) that make the self-supervised init
    `init` (the label-efficiency driver's variant for TraIL-Det's cfg; none for a peer method's own cfg)."""
    from benchmarks.label_efficiency import VARIANTS

    if init not in PRETRAINED_INITS:
        raise ValueError(f"{init}: not a self-supervised init ({', '.join(PRETRAINED_INITS)})")
    if PRETRAIN_CFGS[init] != PRETRAIN_CFG:
        return []
    return [str(x) for x in VARIANTS[init]]


def pretrain_train_args(protocol: Protocol, init: str, data: Path, out_dir: Path) -> List[str]:
    """scripts/train.py arguments of a self-supervised init's pre-training (labels never read)."""
    train_frames = protocol.pretrain_frames // 2
    epochs = max(1, math.ceil(protocol.pretrain_iters / math.ceil(train_frames / PRETRAIN_BATCH)))
    return ["--cfg_file", PRETRAIN_CFGS[init], "--output_dir", str(out_dir), "--epochs", str(epochs),
            "--batch_size", str(PRETRAIN_BATCH), "--workers", "0", "--max_ckpt_save_num", "1",
            "--logger_iter_interval", "50", "--set", "DATA_CONFIG.DATA_PATH", str(data), *pretrain_sets(init)]


# self-supervised init -> its pre-training cfg (the peers: issue 35's methods on the same backbone, frames and steps)
PRETRAIN_CFGS = {"trail": PRETRAIN_CFG, "trail_pc_views": PRETRAIN_CFG, "trail_lr3e4": PRETRAIN_CFG,
                 "proposalcontrast": PRETRAIN_CFG,
                 "pointcontrast": "cfgs/peer_models/second_tiny_pointcontrast_kitti.yaml",
                 "depthcontrast": "cfgs/peer_models/second_tiny_depthcontrast_kitti.yaml",
                 "occupancy_mae": "cfgs/peer_models/second_tiny_occupancy_mae_kitti.yaml"}
PRETRAINED_INITS = tuple(PRETRAIN_CFGS)


def random_backbone_state(cfg_file: str, data: Path, torch_seed: int) -> Dict:
    """The detector's state_dict as a fresh build under `torch_seed` (dataset built on `data` for the grid)."""
    import torch
    from easydict import EasyDict

    from pcdet_trail.config import cfg_from_list, cfg_from_yaml_file
    from pcdet_trail.datasets import build_dataloader
    from pcdet_trail.models import build_network

    cfg = cfg_from_yaml_file(cfg_file, EasyDict())
    cfg_from_list(["DATA_CONFIG.DATA_PATH", str(data)], cfg)
    dataset, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=1, dist=False, workers=0,
                                     training=False)
    torch.manual_seed(torch_seed)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)
    return {k: v.detach().cpu() for k, v in model.state_dict().items()}


class InitMaker:
    """Makes (once) and returns the checkpoint an init loads: `make(spec)` -> path or None (scratch)."""

    def __init__(self, work: Path, protocol: Protocol, data_for: Callable[[int, int], Path],
                 train: Callable[[int, List[str], Path], float]):
        self.work, self.protocol = Path(work), protocol
        self.data_for, self.train = data_for, train  # (seed, frames) -> dataset root; (seed, args, log) -> seconds
        self._lock = threading.Lock()  # parallel runs wait for one maker of a shared init

    def make(self, spec: RunSpec) -> Optional[Path]:
        with self._lock:
            return self._make(spec)

    def _make(self, spec: RunSpec) -> Optional[Path]:
        if spec.init == "scratch":
            return None
        if spec.init == "supervised":
            return self.supervised()
        if spec.init == "random_reseed":
            return self.random_reseed(spec.nuisance_seed)
        if spec.init == "scratch_jitter":
            return self.scratch_jitter(spec.nuisance_seed)
        if spec.init in PRETRAINED_INITS:
            return self.pretrained(spec.init)
        if spec.init in PARTIAL_INITS:
            return self.partial(spec.init)
        if spec.init in RENORMED_INITS:
            return self.renormed(spec.init, spec.nuisance_seed)
        raise SystemExit(f"campaign: error: init '{spec.init}' has no maker (scratch, supervised, random_reseed, "
                         f"scratch_jitter, "
                         f"{', '.join(PRETRAINED_INITS + tuple(PARTIAL_INITS) + tuple(RENORMED_INITS))})")

    def fingerprint(self, init: str) -> Optional[str]:
        """sha256 of the final pre-training cfg of a self-supervised init (data path left out), else None."""
        init = parent_init(init)
        if init not in PRETRAINED_INITS:
            return None
        from benchmarks.campaign.runner import cfg_sha256

        return cfg_sha256(pretrain_train_args(self.protocol, init, Path("data"), Path("out")))

    def pretrained_dir(self, init: str) -> Path:
        p = self.protocol
        return (self.work / "inits" /
                f"{init}_s{p.pretrain_seed}_{p.pretrain_frames}_i{p.pretrain_iters}_{self.fingerprint(init)[:10]}")

    def pretrained(self, init: str) -> Path:
        out_dir = self.pretrained_dir(init)
        data = self.data_for(self.protocol.pretrain_seed, self.protocol.pretrain_frames)
        return self._trained_backbone(out_dir, pretrain_train_args(self.protocol, init, data, out_dir))

    def partial(self, init: str) -> Path:
        """`init`'s modules of its parent's backbone file, written beside the parent's folder."""
        from pcdet_trail.utils.checkpoint import load_checkpoint

        parent, modules = PARTIAL_INITS[init]
        out = self.pretrained_dir(parent).with_name(f"{self.pretrained_dir(parent).name}_{'_'.join(modules)}")
        backbone = out / "backbone.pth"
        if backbone.is_file():
            return backbone
        ckpt = load_checkpoint(self.pretrained(parent))
        return write_backbone(ckpt["model_state"], backbone, {"epoch": ckpt.get("epoch"), "it": ckpt.get("it")},
                              modules)

    def renormed(self, init: str, nuisance_seed: int) -> Path:
        """The parent's backbone with every conv weight at the norm it has in scratch's own init (torch seed =
        the nuisance seed), written beside the parent's folder (`renormed_state`)."""
        from pcdet_trail.utils.checkpoint import load_checkpoint

        parent = RENORMED_INITS[init]
        out = self.pretrained_dir(parent).with_name(f"{self.pretrained_dir(parent).name}_renorm{nuisance_seed}")
        backbone = out / "backbone.pth"
        if backbone.is_file():
            return backbone
        ckpt = load_checkpoint(self.pretrained(parent))
        data = self.data_for(self.protocol.sim_seed, self.protocol.kitti_frames)
        scratch = random_backbone_state(self.protocol.detector_cfg, data, nuisance_seed)
        return write_backbone(renormed_state(kept_state(ckpt["model_state"]), scratch), backbone,
                              {"epoch": ckpt.get("epoch"), "it": ckpt.get("it")})

    def cost(self, init: str) -> Optional[Dict]:
        """What making `init` cost (`COST_FILE`: wall and CPU seconds, peak memory of its training, the machine), or
        None for inits that train nothing or whose training was not measured (made before 2026-12-25)."""
        init = parent_init(init)
        if init in PRETRAINED_INITS:
            where = self.pretrained_dir(init)
        elif init == "supervised":
            where = self.supervised_dir()
        else:
            return None
        path = where / COST_FILE
        return json.loads(path.read_text()) if path.is_file() else None

    def supervised_dir(self) -> Path:
        p = self.protocol
        return self.work / "inits" / f"supervised_s{p.pretrain_seed}_{p.pretrain_frames}_i{p.pretrain_iters}"

    def supervised(self) -> Path:
        out_dir = self.supervised_dir()
        data = self.data_for(self.protocol.pretrain_seed, self.protocol.pretrain_frames)
        return self._trained_backbone(out_dir, supervised_train_args(self.protocol, data, out_dir))

    def _trained_backbone(self, out_dir: Path, args: List[str]) -> Path:
        """`out_dir/backbone.pth`: the transferred modules of train.py's last checkpoint (trained if missing)."""
        from pcdet_trail.utils.checkpoint import load_checkpoint

        backbone = out_dir / "backbone.pth"
        if backbone.is_file():
            return backbone
        ckpts = sorted((out_dir / "ckpt").glob("checkpoint_epoch_*.pth"),
                       key=lambda p: int(p.stem.rsplit("_", 1)[1]))
        epochs = int(args[args.index("--epochs") + 1])
        if not ckpts or not ckpts[-1].stem.endswith(f"_{epochs}"):
            cost: Dict = {}
            self.train(0, args, out_dir / "run.log", cost)
            if cost:  # a training resumed from a checkpoint of another process measures only its own part
                from benchmarks.campaign.runner import machine_facts
                from pcdet_trail.utils.common_utils import atomic_write_bytes

                cost.update(resumed=bool(ckpts), **machine_facts())
                atomic_write_bytes(out_dir / COST_FILE, json.dumps(cost, indent=1).encode())
            ckpts = [out_dir / "ckpt" / f"checkpoint_epoch_{epochs}.pth"]
        ckpt = load_checkpoint(ckpts[-1])
        return write_backbone(ckpt["model_state"], backbone, {"epoch": ckpt.get("epoch"), "it": ckpt.get("it")})

    def random_reseed(self, nuisance_seed: int) -> Path:
        seed = RESEED_OFFSET + nuisance_seed
        backbone = self.work / "inits" / f"random_reseed_{seed}" / "backbone.pth"
        if backbone.is_file():
            return backbone
        data = self.data_for(self.protocol.sim_seed, self.protocol.kitti_frames)
        state = random_backbone_state(self.protocol.detector_cfg, data, seed)
        return write_backbone(state, backbone, {"epoch": 0, "it": 0})

    def scratch_jitter(self, nuisance_seed: int) -> Path:
        backbone = self.work / "inits" / f"scratch_jitter_{nuisance_seed}" / "backbone.pth"
        if backbone.is_file():
            return backbone
        data = self.data_for(self.protocol.sim_seed, self.protocol.kitti_frames)
        state = jittered(random_backbone_state(self.protocol.detector_cfg, data, nuisance_seed),
                         JITTER_OFFSET + nuisance_seed)
        return write_backbone(state, backbone, {"epoch": 0, "it": 0})


def jittered(state: Dict, seed: int, scale: float = JITTER_SCALE) -> Dict:
    """`state` with every floating parameter of the transferred modules times 1 + scale N(0, 1) (BatchNorm running
    statistics and counters, i.e. `running_*` / `num_batches_tracked`, left as they are)."""
    import torch

    gen = torch.Generator().manual_seed(seed)
    out = {}
    for key, value in state.items():
        is_buffer = key.rsplit(".", 1)[-1].startswith(("running_", "num_batches_tracked"))
        if key.split(".")[0] in TRANSFERRED_MODULES and value.is_floating_point() and not is_buffer:
            noise = torch.randn(value.shape, generator=gen, dtype=torch.float64)
            value = (value.double() * (1.0 + scale * noise)).to(value.dtype)
        out[key] = value
    return out


def renormed_state(state: Dict, reference: Dict) -> Dict:
    """`state` with every conv weight (a parameter of >= 2 dims) of the transferred modules scaled to the norm of
    the same tensor in `reference`. Every such conv of SECOND's backbones feeds a BatchNorm, so in training (batch
    statistics) the rescaled backbone computes the same function as `state`; what changes is the optimizer's step
    relative to the weights (Adam moves each weight by ~lr, so a weight 30 % larger moves 23 % less). It separates
    "a pre-trained backbone fits slowly because its weights grew" from "... because of what its features hold"."""
    out = dict(state)
    for key, value in state.items():
        if key.split(".")[0] in TRANSFERRED_MODULES and value.is_floating_point() and value.dim() >= 2:
            norm = value.double().norm()
            if norm > 0:
                out[key] = (value.double() * (reference[key].double().norm() / norm)).to(value.dtype)
    return out
