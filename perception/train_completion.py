"""`drake-recon train completion`: the completion network on the project's partial part clouds.

Samples are composed at every step from the segmentation pairs and the parts' surfaces
(`drake-recon data segmentation`, then `drake-recon data completion`): each moving part
(its rest points plus its opened points moved back, with the robot's fit error on the
motion and on the opened amount) and the static body with its revealed interior (motion
vector all zeros). Each goes into the part frame (bounding-box centre at 0, diagonal 1,
the authors' release), 2,048 FPS points in; the loss is SeedFormer's: Chamfer (L1) at
every stage against as many points of the ground-truth surface.
"""

from __future__ import annotations

import csv
import dataclasses as dc
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from drake_recon.config import MODELS_DIR
from drake_recon.errors import InputError
from drake_recon.metrics import chamfer, emd, floor_draw
from perception.completion_data import moving_partial, static_partial
from perception.completion_net import MOTION_DIM, CompletionNet, CompletionNetConfig, PartFrame
from perception.object_datasets import object_of, split_files
from perception.sampling import farthest_point_indices
from perception.segmentation_data import MotionNoise, noisy_axis
from perception.weights import earlier_log, lineage, model_card, publish, shown

EVAL_POINTS = 2048  # samples per part for CD and EMD (DESIGN.md section 5)
RANGE_ERROR = 0.05  # share of the opened amount the fit gets wrong (bench robot: range error about 5 %)


@dc.dataclass
class CompletionSample:
    """One part: its partial cloud and the truth, in the object's normalised frame, and M."""

    partial: np.ndarray  # (N, 3)
    truth: np.ndarray  # (8192, 3) ground-truth surface samples
    motion: np.ndarray  # (7,) object frame; zeros for the static body
    category: str
    part: str
    seed: int


@dc.dataclass
class CompletionTrainConfig:
    data: str = "data/completion"
    pairs: str = "data/segmentation"
    out: str = str(MODELS_DIR / "completion.pt")
    epochs: int = 8
    batch: int = 8
    lr: float = 1e-3
    weight_decay: float = 1e-4
    val_share: float = 0.1
    seed: int = 0
    threads: int = 2
    init: str = ""  # weights to go on from: a long training split into runs that each fit a session


def _to_object_frame(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def object_samples(pairs_file: Path, surfaces_file: Path, rng: np.random.Generator | None) -> list[CompletionSample]:
    """Every part of one object; ``rng`` puts the fit's error on the motions (None: the true ones)."""
    with np.load(pairs_file) as z:
        d = {k: z[k] for k in z.files}
    with np.load(surfaces_file) as z:
        surfaces, T, names = z["surfaces"], z["T_NW"], [str(n) for n in z["part_names"]]
    category, seed = object_of(pairs_file)
    noise = MotionNoise()
    out = [CompletionSample(_to_object_frame(T, static_partial(d).points), surfaces[0], np.zeros(MOTION_DIM, np.float32),
                            category, names[0], seed)]
    for j, part in enumerate(d["part"]):
        kind, origin, direction, amount = str(d["joint_type"][j]), d["joint_origin"][j], d["joint_direction"][j], float(d["opened"][j])
        if rng is not None:  # the robot's fit: a slightly wrong axis and range
            direction = noisy_axis(direction, rng, noise.direction_deg)
            origin = origin + rng.normal(0.0, noise.position / float(np.linalg.norm(T[:3, 0])), 3)
            amount *= 1.0 + rng.normal(0.0, RANGE_ERROR)
        partial = moving_partial(d, j, (kind, origin, direction, amount))
        R = T[:3, :3] / np.linalg.norm(T[:3, 0])
        m = np.concatenate([[1.0 if kind == "revolute" else 0.0], _to_object_frame(T, origin), R @ direction])
        out.append(CompletionSample(_to_object_frame(T, partial.points), surfaces[int(part)], m.astype(np.float32), category,
                                    names[int(part)], seed))
    return out


def matched_files(data: Path, pairs: Path, val_share: float) -> tuple[list[tuple[Path, Path]], list[tuple[Path, Path]]]:
    train, val = split_files(data, val_share, "completion")
    missing = [f.name for f in train + val if not (pairs / f.name).is_file()]
    if missing:
        raise InputError(f"{len(missing)} objects of {data} have no scan pairs in {pairs} (e.g. {missing[0]}): "
                         f"run `drake-recon data segmentation --out {pairs}`")
    return [(pairs / f.name, f) for f in train], [(pairs / f.name, f) for f in val]


def network_input(sample: CompletionSample, n: int, rng: np.random.Generator) -> tuple[PartFrame, np.ndarray, np.ndarray]:
    frame = PartFrame.of(sample.partial)
    idx = farthest_point_indices(sample.partial, n, rng)
    return frame, frame.to(sample.partial[idx]), frame.motion(sample.motion)


def chamfer_l1(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """SeedFormer's CD-L1: mean nearest-neighbour distance both ways (not squared)."""
    d = torch.cdist(a, b)
    return 0.5 * (d.min(2)[0].mean() + d.min(1)[0].mean())


def loss_of(net: CompletionNet, batch: list[CompletionSample], rng: np.random.Generator) -> tuple[torch.Tensor, list[float]]:
    inputs = [network_input(s, net.config.n_input, rng) for s in batch]
    stages = net(torch.from_numpy(np.stack([x for _, x, _ in inputs])), torch.from_numpy(np.stack([m for _, _, m in inputs])))
    truth = [frame.to(s.truth) for (frame, _, _), s in zip(inputs, batch)]
    losses = []
    for out in stages:
        n = out.shape[1]
        gt = torch.from_numpy(np.stack([t[rng.choice(len(t), n, replace=n > len(t))] for t in truth]))
        losses.append(chamfer_l1(out, gt))
    return sum(losses), [v.item() for v in losses]


def evaluate(net: CompletionNet, samples: list[CompletionSample], seed: int = 1,
             with_emd: bool = True) -> tuple[list[dict], list[np.ndarray]]:
    """E_comp per part (object's normalised frame): CD x1e3 and EMD x1e2 on 2,048 points, the CD floor, the time;
    and the completed clouds so scored. EMD (an exact matching, 0.6 s a part) can be left out of the per-epoch validation."""
    rng = np.random.default_rng(seed)
    rows, clouds = [], []
    for s in samples:
        t = time.perf_counter()
        frame, x, m = network_input(s, net.config.n_input, rng)
        completed = frame.back(net.complete(x, m))
        infer = time.perf_counter() - t
        pred = completed[farthest_point_indices(completed, EVAL_POINTS, rng)]
        first = rng.choice(len(s.truth), EVAL_POINTS, replace=False)
        gt, other = s.truth[first], s.truth[floor_draw(len(s.truth), first, EVAL_POINTS, rng)]
        rows.append({"category": s.category, "part": s.part, "static": not s.motion.any(), "E_comp_cd": chamfer(pred, gt) * 1e3,
                     "E_comp_emd": emd(pred, gt) * 1e2 if with_emd else float("nan"), "cd_floor": chamfer(other, gt) * 1e3,
                     "emd_floor": emd(other, gt) * 1e2 if with_emd else float("nan"),
                     "partial_cd": chamfer(s.partial[farthest_point_indices(s.partial, EVAL_POINTS, rng)], gt) * 1e3,
                     "infer_s": infer})
        clouds.append(completed)
    return rows, clouds


def train(config: CompletionTrainConfig, quiet: bool = False) -> dict:
    torch.manual_seed(config.seed)
    torch.set_num_threads(config.threads)
    rng = np.random.default_rng(config.seed)
    train_files, val_files = matched_files(Path(config.data), Path(config.pairs), config.val_share)
    val = [s for p, f in val_files for s in object_samples(p, f, np.random.default_rng(1))]
    say = (lambda *_: None) if quiet else (lambda m: print(f"[train] {m}", file=sys.stderr, flush=True))
    net = CompletionNet.load(Path(config.init)) if config.init else CompletionNet(CompletionNetConfig())
    before = getattr(net, "card", {}).get("facts", {})
    opt = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    out = Path(config.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    log_path = out.with_suffix(".csv")
    t0 = time.perf_counter()
    history = []
    decay = None
    columns = ["epoch", "step", "cd_l1_stages", "total", "wall_s"]
    earlier, epoch0, step, wall0 = earlier_log(config.init, columns)
    with open(log_path, "w", newline="") as fh:
        log = csv.writer(fh)
        log.writerow(columns)
        log.writerows(earlier)
        for epoch in range(config.epochs):
            # The fit's error drawn afresh every epoch: the same part never comes back the same.
            samples = [s for p, f in train_files for s in object_samples(p, f, rng)]
            if decay is None:
                say(f"completion: {len(samples)} training parts of {len(train_files)} objects, {len(val)} validation parts")
                decay = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(config.epochs * math.ceil(len(samples) / config.batch), 1))
            order = rng.permutation(len(samples))
            bar = tqdm(range(0, len(order), config.batch), desc=f"epoch {epoch + 1}/{config.epochs}", unit="batch",
                       file=sys.stderr, disable=quiet)
            for s in bar:
                loss, stages = loss_of(net, [samples[k] for k in order[s:s + config.batch]], rng)
                opt.zero_grad()
                loss.backward()
                opt.step()
                decay.step()
                step += 1
                log.writerow([epoch0 + epoch, step, " ".join(f"{v:.5f}" for v in stages), f"{loss.item():.5f}",
                             f"{wall0 + time.perf_counter() - t0:.1f}"])
                bar.set_postfix({"final_cd_l1": f"{stages[-1]:.4f}"})
            fh.flush()
            if val:
                rows, _ = evaluate(net, val, with_emd=epoch == config.epochs - 1)
                m = {k: float(np.mean([r[k] for r in rows])) for k in ("E_comp_cd", "E_comp_emd", "cd_floor", "partial_cd")}
                history.append({"epoch": epoch, **m})
                say(f"epoch {epoch + 1}: " + ", ".join(f"{k} {v:.4f}" for k, v in m.items()))
    wall = time.perf_counter() - t0
    card = model_card(
        "Completion network (SeedFormer-style, conditioned on the motion vector)",
        "Point backbone shared with the other networks (plain PyTorch, CPU), a seed generator and upsampling "
        "transformers; completes one part's partial cloud (2,048 points in, 4,096 out) in the part frame.",
        {"data": f"{len(train_files)} training objects (their static bodies and moving parts), {len(val)} parts of "
                 f"{len(val_files)} held-out training-split objects for validation; `drake-recon data segmentation` "
                 "then `drake-recon data completion`",
         "partial clouds": "cut from the noisy scans by ground-truth labels; moving parts brought back by the true "
                           f"motion with the robot's fit error ({MotionNoise().direction_deg} deg, "
                           f"{MotionNoise().position} units, {RANGE_ERROR:.0%} of the range)",
         "command": f"drake-recon train completion --data {config.data} --pairs {config.pairs} --out {shown(out)} "
                    f"--epochs {config.epochs}" + (f" --init {shown(Path(config.init))} --lr {config.lr:g}" if config.init else ""),
         **({"continued_from": lineage(config.init, before)} if config.init else {}),
         "loss": "Chamfer-L1 at every stage (seeds, coarse, each upsampling)",
         "metrics": "object's normalised frame, 2,048 points: CD x1e3, EMD x1e2; cd_floor = two 2,048-point draws of the 8,192 truth samples"},
        net, config, history, wall, log_path)
    say(f"{publish(net, out, card)} after {wall / 60:.1f} min")
    return card
