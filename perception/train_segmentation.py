"""`drake-recon train segmentation`: the segmentation network or one of its two ablations.

Pairs are composed from the scans of `drake-recon data segmentation` at every step: C0 at
rest or, for half of them where the object has another part, as the loop holds it after
that part (its points out, its revealed interior in); 4,096 FPS points per scan. The
motion vector is the ground-truth joint put where the robot's fit puts it, with the fit's
error times five (``MotionNoise``): the robot's own fits exist only for the few objects
`bench robot` runs, too few to train on. Augmentation: a yaw of up to 15 degrees about
the box's vertical line (both scans and M), a residual misregistration of C1 against C0
(what ICP leaves of the base's localisation error), and 2 mm point jitter. Cross-entropy
weighed 0.6 on the start scan and 0.4 on the end scan (the authors' release: 0.8 / 0.2);
Adam with weight decay 1e-4, cosine decay. ``lovasz_weight`` adds the Lovász-softmax loss (Berman et
al., CVPR 2018), a surrogate of each pair's mIoU, the figure itself; ``init`` goes on from
shipped weights (a fine-tune).
"""

from __future__ import annotations

import csv
import dataclasses as dc
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from drake_recon.config import MODELS_DIR
from drake_recon.errors import InputError
from drake_recon.metrics import mean_iou, segmentation_accuracy
from perception.object_datasets import object_of, split_files
from perception.segmentation_data import END_CLASSES, START_CLASSES, MotionNoise, ScanPair, built_with, make_pair
from perception.segmentation_net import SegmentationNet, SegmentationNetConfig
from perception.weights import earlier_log, lineage, model_card, oversample_option, publish, shown

MODEL_FILES = {"full": "segmentation.pt", "wo_motion": "segmentation_wo_motion.pt", "baseline": "segmentation_baseline.pt"}


@dc.dataclass
class SegTrainConfig:
    data: str = "data/segmentation"
    variant: str = "full"
    out: str = ""  # default: models/ + MODEL_FILES[variant]
    epochs: int = 8
    batch: int = 4
    lr: float = 2e-3
    weight_decay: float = 1e-4
    # The release weighs 0.8 start + 0.2 end; the end scan's three classes are the harder task (validation mIoU
    # 0.896 end against 0.968 start at 0.8), and its labels cut the part and the revealed interior the loop keeps.
    start_weight: float = 0.6
    lovasz_weight: float = 0.0  # beside the cross-entropy, on both scans with the same start/end shares
    init: str = ""  # weights to go on from (a fine-tune)
    oversample: tuple = ()  # ((category, K), ...): each of its pairs drawn K times an epoch
    updated_share: float = 0.5  # pairs whose C0 is the loop's update after another part
    yaw_jitter_deg: float = 15.0
    misregistration: tuple = (0.004, 0.5)  # normalised units and degrees (sigma) of C1 against C0
    point_jitter: float = 0.002  # normalised units
    val_share: float = 0.1
    seed: int = 0
    threads: int = 2

    def __post_init__(self):
        if not self.out:
            self.out = str(MODELS_DIR / MODEL_FILES.get(self.variant, f"segmentation_{self.variant}.pt"))


def load_objects(files: list[Path]) -> list[dict]:
    objects = []
    for f in files:
        with np.load(f) as z:
            d = {k: z[k] for k in z.files}
        d["category"] = object_of(f)[0]
        objects.append(d)
    return objects


def pair_index(objects: list[dict]) -> list[tuple[int, int]]:
    return [(i, j) for i, d in enumerate(objects) for j in range(len(d["part"]))]


def compose(objects: list[dict], item: tuple[int, int], rng: np.random.Generator, updated_share: float) -> ScanPair:
    i, j = item
    d = objects[i]
    others = [u for u in range(len(d["part"])) if u != j]
    updated = int(rng.choice(others)) if others and rng.random() < updated_share else None
    return make_pair(d, j, rng, updated)


def augment(pair: ScanPair, rng: np.random.Generator, config: SegTrainConfig) -> ScanPair:
    """Yaw about the box's vertical line on everything; C1 misregistered and both jittered."""
    c = np.array([0.5, 0.5, 0.5])
    R = Rotation.from_euler("z", rng.uniform(-config.yaw_jitter_deg, config.yaw_jitter_deg), degrees=True).as_matrix()
    shift, tilt = config.misregistration
    R1 = Rotation.from_euler("z", rng.normal(0.0, tilt), degrees=True).as_matrix() @ R
    t1 = rng.normal(0.0, shift, 3) * np.array([1.0, 1.0, 0.3])  # the base drifts in the plane
    m = pair.motion.copy()
    m[1:4] = (m[1:4] - c) @ R.T + c
    m[4:7] = m[4:7] @ R.T
    xyz0 = (pair.xyz0 - c) @ R.T + c + rng.normal(0.0, config.point_jitter, pair.xyz0.shape)
    xyz1 = (pair.xyz1 - c) @ R1.T + c + t1 + rng.normal(0.0, config.point_jitter, pair.xyz1.shape)
    return dc.replace(pair, xyz0=xyz0.astype(np.float32), normals0=(pair.normals0 @ R.T).astype(np.float32),
                      xyz1=xyz1.astype(np.float32), normals1=(pair.normals1 @ R1.T).astype(np.float32), motion=m.astype(np.float32))


def to_batch(pairs: list[ScanPair]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.stack([getattr(p, k) for p in pairs]))
            for k in ("xyz0", "normals0", "xyz1", "normals1", "motion", "labels0", "labels1")}


def lovasz_softmax(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """The Lovász extension of 1 - IoU, per pair and class, averaged: mIoU is per pair, so a table's dozen revealed
    points weigh what a door's thousand do, which the pooled cross-entropy does not see. A class absent from the
    truth costs its highest probability, as the figure counts a predicted absent class. (Hand-written: no kept
    PyTorch library ships it short of a model zoo.)"""
    probs = logits.softmax(-1)
    losses = []
    for p, y in zip(probs, labels):
        for c in range(p.shape[-1]):
            fg = (y == c).float()
            errors, order = (fg - p[:, c]).abs().sort(descending=True)
            fg = fg[order]
            jaccard = 1.0 - (fg.sum() - fg.cumsum(0)) / (fg.sum() + (1.0 - fg).cumsum(0))
            losses.append(errors @ torch.cat([jaccard[:1], jaccard[1:] - jaccard[:-1]]))
    return torch.stack(losses).mean()


def loss_of(net: SegmentationNet, batch: dict, start_weight: float, lovasz_weight: float = 0.0) -> tuple[torch.Tensor, dict[str, float]]:
    l0, l1 = net(batch["xyz0"], batch["normals0"], batch["xyz1"], batch["normals1"], batch["motion"])
    ce0 = torch.nn.functional.cross_entropy(l0.reshape(-1, l0.shape[-1]), batch["labels0"].reshape(-1))
    ce1 = torch.nn.functional.cross_entropy(l1.reshape(-1, l1.shape[-1]), batch["labels1"].reshape(-1))
    parts = {"ce_start": ce0, "ce_end": ce1}
    if lovasz_weight:
        parts |= {"lovasz_start": lovasz_softmax(l0, batch["labels0"]), "lovasz_end": lovasz_softmax(l1, batch["labels1"])}
    start = parts["ce_start"] + lovasz_weight * parts.get("lovasz_start", 0.0)
    end = parts["ce_end"] + lovasz_weight * parts.get("lovasz_end", 0.0)
    return start_weight * start + (1 - start_weight) * end, {k: v.item() for k, v in parts.items()}


def score_pairs(net: SegmentationNet, pairs: list[ScanPair], label: Callable[[ScanPair], tuple] | None = None) -> list[dict]:
    """The four figures of each pair, and its inference time; ``label`` (default the network once, ``net.predict``)
    gives the pair's labels."""
    label = label or net.predict
    rows = []
    for p in pairs:
        t = time.perf_counter()
        y0, y1 = label(p)
        rows.append({"mIoU_start": mean_iou(y0, p.labels0, len(START_CLASSES)), "mIoU_end": mean_iou(y1, p.labels1, len(END_CLASSES)),
                     "A_seg_start": segmentation_accuracy(y0, p.labels0), "A_seg_end": segmentation_accuracy(y1, p.labels1),
                     "infer_s": time.perf_counter() - t,
                     "end_counts": [(np.count_nonzero((y1 == c) & (p.labels1 == c)), np.count_nonzero((y1 == c) | (p.labels1 == c)))
                                    for c in range(len(END_CLASSES))]})
    return rows


FIGURES = ("mIoU_start", "mIoU_end", "A_seg_start", "A_seg_end")


def validation_pairs(objects: list[dict], seed: int = 1) -> list[ScanPair]:
    """Fixed pairs of the held-out objects: C0 at rest, the motion with the training noise."""
    rng = np.random.default_rng(seed)
    return [make_pair(objects[i], j, rng, None, MotionNoise()) for i, j in pair_index(objects)]


def train(config: SegTrainConfig, quiet: bool = False) -> dict:
    torch.manual_seed(config.seed)
    torch.set_num_threads(config.threads)
    rng = np.random.default_rng(config.seed)
    train_files, val_files = split_files(Path(config.data), config.val_share, "segmentation")
    objects = load_objects(train_files)
    items = pair_index(objects)
    if not items:
        raise InputError(f"no movable part in the training data of {config.data}")
    val = validation_pairs(load_objects(val_files)) if val_files else []
    say = (lambda *_: None) if quiet else (lambda m: print(f"[train] {m}", file=sys.stderr, flush=True))
    say(f"segmentation ({config.variant}): {len(items)} training pairs from {len(objects)} objects, {len(val)} validation pairs"
        + (", oversampled " + ", ".join(f"{c} x{k}" for c, k in config.oversample) if config.oversample else ""))
    net = SegmentationNet.load(Path(config.init)) if config.init else SegmentationNet(SegmentationNetConfig(variant=config.variant))
    if net.config.variant != config.variant:
        raise InputError(f"{config.init} holds the {net.config.variant!r} variant, not {config.variant!r}")
    before = getattr(net, "card", {}).get("facts", {})
    draws = np.repeat(np.arange(len(items)), [dict(config.oversample).get(objects[i]["category"], 1) for i, _ in items])
    opt = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    decay = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(config.epochs * math.ceil(len(draws) / config.batch), 1))
    out = Path(config.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    log_path = out.with_suffix(".csv")
    t0 = time.perf_counter()
    history = []
    columns = ["epoch", "step", "ce_start", "ce_end", "lovasz_start", "lovasz_end", "total", "wall_s"]
    earlier, epoch0, step, wall0 = earlier_log(config.init, columns)
    with open(log_path, "w", newline="") as fh:
        log = csv.writer(fh)
        log.writerow(columns)
        log.writerows(earlier)
        for epoch in range(config.epochs):
            order = rng.permutation(draws)
            bar = tqdm(range(0, len(order), config.batch), desc=f"epoch {epoch + 1}/{config.epochs}", unit="batch",
                       file=sys.stderr, disable=quiet)
            for s in bar:
                pairs = [augment(compose(objects, items[k], rng, config.updated_share), rng, config) for k in order[s:s + config.batch]]
                loss, parts = loss_of(net, to_batch(pairs), config.start_weight, config.lovasz_weight)
                opt.zero_grad()
                loss.backward()
                opt.step()
                decay.step()
                step += 1
                log.writerow([epoch0 + epoch, step, *(f"{parts[k]:.5f}" if k in parts else "" for k in columns[2:6]),
                              f"{loss.item():.5f}", f"{wall0 + time.perf_counter() - t0:.1f}"])
                bar.set_postfix({k: f"{v:.4f}" for k, v in parts.items()})
            fh.flush()
            if val:
                rows = score_pairs(net, val)
                m = {k: float(np.mean([r[k] for r in rows])) for k in FIGURES}
                history.append({"epoch": epoch, **m})
                say(f"epoch {epoch + 1}: " + ", ".join(f"{k} {v:.4f}" for k, v in m.items()))
    wall = time.perf_counter() - t0
    names = {"full": "joint encoding of both scans with the motion vector (the paper's)",
             "wo_motion": "ablation: without the motion vector", "baseline": "ablation (Seg-baseline): each scan encoded on its own"}
    card = model_card(
        f"Segmentation network ({config.variant})",
        f"PointNeXt-style backbone (shared with the interaction network, plain PyTorch, CPU), {names[config.variant]}; "
        "labels C0 static/moving and C1 static/moving/revealed interior, trained on noisy scan pairs of the "
        "project's generated objects.",
        {"data": f"{len(items)} pairs of {len(train_files)} training objects (C0 at rest or updated after another part), "
                 f"{len(val)} pairs of {len(val_files)} held-out training-split objects for validation; "
                 f"`drake-recon data segmentation{built_with(Path(config.data))}`",
         "motion": "ground-truth joints placed as the robot's fit places them, with 5x the fit's error "
                   f"({MotionNoise().direction_deg} deg, {MotionNoise().position} units)",
         "command": f"drake-recon train segmentation --variant {config.variant} --data {config.data} "
                    f"--out {shown(out)} --epochs {config.epochs} --start-weight {config.start_weight:g}"
                    + (f" --lovasz-weight {config.lovasz_weight:g}" if config.lovasz_weight else "")
                    + oversample_option(config.oversample)
                    + (f" --init {shown(Path(config.init))} --lr {config.lr:g}" if config.init else ""),
         **({"continued_from": lineage(config.init, before)} if config.init else {}),
         "loss": f"cross-entropy{f' + {config.lovasz_weight:g} Lovász-softmax' if config.lovasz_weight else ''}, "
                 f"{config.start_weight} start + {1 - config.start_weight:.1f} end"},
        net, config, history, wall, log_path)
    say(f"{publish(net, out, card)} after {wall / 60:.1f} min")
    return card
