"""`drake-recon train interaction`: the critic first, then all three decoders under its guidance.

Phase 1 fits the critic (MSE to the label of each labelled pull: the rule's score, or
Where2Act's 0/1 outcome). Phase 2 adds the proposal decoder (cosine loss to the best
labelled direction, on points where some labelled pull works) and the interactability
decoder, with the paper's loss weights (1, 1, 50). The map's target is either the paper's
(``critic``: the critic's mean over 100 directions sampled around the proposal, as
Where2Act scores a point by its critic over its actor's proposals; neither learns from
this term) or, where the labels are dense (the rule), the best labelled pull at the point
(``labels``, the default for rule labels): within this CPU's hour the critic explains
only part of the labels' variance, and a map regressed on it stayed under T_a everywhere.
Adam with weight decay 1e-4 (the authors' release) at 2e-3 with a cosine decay in each
phase; a random yaw of up to 15 degrees (the release turns the cloud by any yaw).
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

from drake_recon.config import MODELS_DIR, PAPER
from drake_recon.errors import InputError
from perception.interaction_net import InteractionNet, InteractionNetConfig
from perception.object_datasets import object_of, split_files
from perception.weights import lineage, model_card, oversample_option, publish, shown
from perception.interaction_rules import cone_directions

LOSS_WEIGHTS = (1.0, 1.0, 50.0)  # critic, proposal, interactability (the paper)
N_GUIDE_DIRS = 100  # directions over which the critic's mean is the interactability target
PROPOSAL_SPREAD_DEG = 10.0  # cone of those directions around the best one: what a proposal's error spans
GUIDE_POINTS = 512  # points per cloud that carry the interactability loss (the critic on 4,096 x 100 is too dear)


@dc.dataclass
class TrainConfig:
    data: str = "data/interaction"
    out: str = str(MODELS_DIR / "interaction.pt")
    epochs_critic: int = 6
    epochs_joint: int = 8
    batch: int = 8
    lr: float = 2e-3  # cosine decay in each phase
    weight_decay: float = 1e-4
    # The release trains at 1e-3 and turns the cloud by any yaw; so trained, the critic stayed at
    # the label mean for three epochs. The robot always scans from the front: a jitter keeps the
    # front a front, and with 2e-3 the critic learns from the first epoch.
    yaw_jitter_deg: float = 15.0
    val_share: float = 0.1  # objects (not states) held out for the model card's metrics
    labels: str = "rule"  # or "where2act": the executed pulls of `drake-recon data interaction --where2act-pulls`
    interactability_target: str = "labels"  # or "critic" (the paper's); sparse Where2Act labels always use "critic"
    seed: int = 0
    threads: int = 2
    init: str = ""  # weights to start from (a fine-tune); their net gains what the current config adds, at zero
    # Each state of these categories drawn this many times an epoch: a trash can's lid is the only part that
    # faces up, in 36 of the 1,008 training states, against a fixed top in most of the others.
    oversample: tuple = (("trashcan", 4),)


@dc.dataclass
class States:
    """Clouds with labelled pulls: ``dirs`` (S, N, K, 3) and ``scores`` (S, N, K), ``weight`` 0 where unlabelled."""

    xyz: np.ndarray
    normals: np.ndarray
    dirs: np.ndarray
    scores: np.ndarray
    weight: np.ndarray
    category: np.ndarray  # (S,) the object category of each state (from its file's name)

    def __len__(self) -> int:
        return len(self.xyz)


def load_states(files: list[Path], labels: str = "rule") -> States:
    parts = [np.load(f) for f in files]
    xyz, normals = (np.concatenate([p[k] for p in parts]) for k in ("xyz", "normals"))
    category = np.concatenate([np.full(len(p["xyz"]), object_of(f)[0]) for p, f in zip(parts, files)])
    if labels == "rule":
        dirs, scores = (np.concatenate([p[k] for p in parts]) for k in ("dirs", "scores"))
        return States(xyz, normals, dirs, scores, np.ones(scores.shape, np.float16), category)
    if labels != "where2act":
        raise InputError(f"unknown label source {labels!r}; use 'rule' or 'where2act'")
    if any("w2a_idx" not in p for p in parts):
        raise InputError("the data holds no Where2Act pulls: build it with `drake-recon data interaction --where2act-pulls N`")
    # Sparse: one slot per point, filled where a pull was executed there.
    S, N = xyz.shape[:2]
    dirs = np.zeros((S, N, 1, 3), np.float16)
    scores = np.zeros((S, N, 1), np.float16)
    weight = np.zeros((S, N, 1), np.float16)
    idx, d, ok = (np.concatenate([p[k] for p in parts]) for k in ("w2a_idx", "w2a_dirs", "w2a_success"))
    rows = np.repeat(np.arange(S), idx.shape[1])
    dirs[rows, idx.ravel(), 0] = d.reshape(-1, 3)
    scores[rows, idx.ravel(), 0] = ok.ravel()
    weight[rows, idx.ravel(), 0] = 1
    return States(xyz, normals, dirs, scores, weight, category)


def rotate_about_vertical(batch: dict, rng: np.random.Generator, max_deg: float) -> dict:
    """Random yaw up to ``max_deg`` about the box centre's vertical line, on points, normals and directions."""
    out = dict(batch)
    for b in range(len(batch["xyz"])):
        a = np.deg2rad(rng.uniform(-max_deg, max_deg))
        R = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]], dtype=torch.float32)
        c = torch.tensor([0.5, 0.5, 0.0])
        out["xyz"][b] = (batch["xyz"][b] - c) @ R.T + c
        out["normals"][b] = batch["normals"][b] @ R.T
        out["dirs"][b] = batch["dirs"][b] @ R.T
    return out


def to_batch(states: States, idx: np.ndarray) -> dict:
    return {"xyz": torch.from_numpy(states.xyz[idx].astype(np.float32)),
            "normals": torch.from_numpy(states.normals[idx].astype(np.float32)),
            "dirs": torch.from_numpy(states.dirs[idx].astype(np.float32)),
            "scores": torch.from_numpy(states.scores[idx].astype(np.float32)),
            "weight": torch.from_numpy(states.weight[idx].astype(np.float32))}


def losses(net: InteractionNet, batch: dict, joint: bool, rng: np.random.Generator, map_target: str = "critic") -> dict[str, torch.Tensor]:
    feats = net.features(batch["xyz"], batch["normals"])
    w = batch["weight"]
    err = (net.score(feats, batch["dirs"]) - batch["scores"]).square()
    out = {"critic": (err * w).sum() / w.sum().clamp(min=1)}
    if not joint:
        return out
    best_score, best_k = (batch["scores"] * w).max(-1)
    best_dir = torch.gather(batch["dirs"], 2, best_k[..., None, None].expand(-1, -1, 1, 3)).squeeze(2)
    works = best_score > 0
    proposal = net.propose(feats)
    cos = (proposal * best_dir).sum(-1)
    out["proposal"] = (1 - cos)[works].mean() if works.any() else cos.sum() * 0
    sel = torch.from_numpy(rng.integers(0, feats.shape[1], (feats.shape[0], GUIDE_POINTS)))
    f_sel = torch.gather(feats, 1, sel[..., None].expand(-1, -1, feats.shape[-1]))
    if map_target == "labels":
        target = torch.gather(best_score, 1, sel)
    else:
        with torch.no_grad():  # the critic guides; it is not trained by this term
            d_sel = torch.gather(proposal, 1, sel[..., None].expand(-1, -1, 3))
            around = cone_directions(d_sel.reshape(-1, 3).numpy(), N_GUIDE_DIRS, rng, PROPOSAL_SPREAD_DEG)
            target = net.score(f_sel.detach(), torch.from_numpy(around).float().reshape(*d_sel.shape[:2], N_GUIDE_DIRS, 3)).mean(-1)
    out["interactability"] = torch.nn.functional.mse_loss(net.interactable(f_sel), target)
    return out


def total(parts: dict[str, torch.Tensor]) -> torch.Tensor:
    w = dict(zip(("critic", "proposal", "interactability"), LOSS_WEIGHTS))
    return sum(w[k] * v for k, v in parts.items())


T_A_GRID = np.round(np.arange(0.30, 0.951, 0.05), 2)  # candidate map thresholds for the calibration


@torch.no_grad()
def evaluate(net: InteractionNet, states: States) -> dict[str, float]:
    """Validation figures: critic MSE, proposal error, and the two decisions the loop makes with I:
    the top point is a good action (rule score above 0.5), and termination fires exactly on the
    clouds where no movable part the cup can seal on is left (fewer than T_c points with a
    working pull), at the paper's T_a and at the T_a of the grid that does best (ties: higher)."""
    net.eval()
    mse, cos_err, top_good, maps, live = [], [], 0, [], []
    for i in range(len(states)):
        b = to_batch(states, np.array([i]))
        f = net.features(b["xyz"], b["normals"])
        mse.append(torch.nn.functional.mse_loss(net.score(f, b["dirs"]), b["scores"]).item())  # vs the rule
        best_score, best_k = b["scores"][0].max(-1)
        best_dir = b["dirs"][0][torch.arange(len(best_k)), best_k]
        works = best_score > 0
        if works.any():
            cos_err.append((1 - (net.propose(f)[0] * best_dir).sum(-1))[works].mean().item())
        I = net.interactable(f)[0]
        maps.append(I.numpy())
        live.append(is_live(b["scores"][0].numpy()))
        if live[-1]:
            top_good += best_score[I.argmax()].item() > 0.5
    net.train()
    T_a, correct = calibrate_T_a(maps, live)
    return {"critic_mse": float(np.mean(mse)), "proposal_1_minus_cos": float(np.mean(cos_err)) if cos_err else float("nan"),
            "top_point_good": top_good / max(int(sum(live)), 1), "termination_correct": termination_correct(maps, live, PAPER.T_a),
            "T_a_calibrated": T_a, "termination_correct_calibrated": correct}


def is_live(scores: np.ndarray) -> bool:
    """A state the loop must go on from: at least T_c points with a working pull (rule scores (N, K))."""
    return bool(np.count_nonzero(scores.max(-1) > 0) >= PAPER.T_c)


def termination_correct(maps: list[np.ndarray], live: list[bool], T_a: float) -> float:
    """The share of states where the termination rule at ``T_a`` stops exactly on the states that are not live."""
    stops = np.array([np.count_nonzero(I > T_a) < PAPER.T_c for I in maps])
    return float(np.mean(stops != np.array(live)))


def calibrate_T_a(maps: list[np.ndarray], live: list[bool]) -> tuple[float, float]:
    """The T_a of the grid at which termination is right most often (ties: the higher), and that share."""
    scores = [termination_correct(maps, live, t) for t in T_A_GRID]
    best = int(len(scores) - 1 - np.argmax(scores[::-1]))
    return float(T_A_GRID[best]), scores[best]


def warm_start(path: str) -> InteractionNet:
    """A net of the current config holding the weights at ``path``; what they lack (the global context) starts at zero."""
    old = InteractionNet.load(Path(path))
    net = InteractionNet(dc.replace(old.config, global_context=InteractionNetConfig().global_context))
    missing, unexpected = net.load_state_dict(old.state_dict(), strict=False)
    if unexpected or any(not k.startswith("context.") for k in missing):
        raise InputError(f"{path} holds another network than the interaction network's config")
    net.card = old.card  # what the new card's lineage names
    return net


def train(config: TrainConfig, quiet: bool = False) -> dict:
    torch.manual_seed(config.seed)
    torch.set_num_threads(config.threads)
    rng = np.random.default_rng(config.seed)
    train_files, val_files = split_files(Path(config.data), config.val_share, "interaction")
    tr = load_states(train_files, config.labels)
    va = load_states(val_files, "rule") if val_files else None  # judged by the rule either way, so the two compare
    say = (lambda *_: None) if quiet else (lambda m: print(f"[train] {m}", file=sys.stderr, flush=True))
    say(f"{len(tr)} training states from {len(train_files)} objects, {len(va) if va else 0} validation states")
    net = warm_start(config.init) if config.init else InteractionNet(InteractionNetConfig())
    before = getattr(net, "card", {}).get("facts", {})
    draws = np.array([dict(config.oversample).get(c, 1) for c in tr.category])
    opt = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    out = Path(config.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    log_path = out.with_suffix(".csv")
    t0 = time.perf_counter()
    history = []
    with open(log_path, "w", newline="") as fh:
        log = csv.writer(fh)
        log.writerow(["phase", "epoch", "step", "critic", "proposal", "interactability", "total", "wall_s"])
        step = 0
        phases = [("critic", config.epochs_critic, config.lr), ("joint", config.epochs_joint, config.lr / 2)]
        map_target = "critic" if config.labels == "where2act" else config.interactability_target
        for phase, epochs, lr in phases:
            for group in opt.param_groups:  # a full restart of the rate in phase 2 undid the critic's progress
                group["lr"] = group["initial_lr"] = lr
            decay = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(epochs * math.ceil(draws.sum() / config.batch), 1))
            for epoch in range(epochs):
                order = rng.permutation(np.repeat(np.arange(len(tr)), draws))
                bar = tqdm(range(0, len(order), config.batch), desc=f"{phase} {epoch + 1}/{epochs}", unit="batch",
                           file=sys.stderr, disable=quiet)
                for s in bar:
                    batch = rotate_about_vertical(to_batch(tr, order[s:s + config.batch]), rng, config.yaw_jitter_deg)
                    parts = losses(net, batch, phase == "joint", rng, map_target)
                    loss = total(parts)
                    opt.zero_grad()
                    loss.backward()
                    opt.step()
                    decay.step()
                    step += 1
                    vals = {k: v.item() for k, v in parts.items()}
                    log.writerow([phase, epoch, step, *(f"{vals.get(k, float('nan')):.5f}" for k in ("critic", "proposal", "interactability")),
                                  f"{loss.item():.5f}", f"{time.perf_counter() - t0:.1f}"])
                    bar.set_postfix({k: f"{v:.4f}" for k, v in vals.items()})
                fh.flush()
                if va is not None:
                    m = evaluate(net, va)
                    history.append({"phase": phase, "epoch": epoch, **m})
                    say(f"{phase} epoch {epoch + 1}: " + ", ".join(f"{k} {v:.4f}" for k, v in m.items()))
    wall = time.perf_counter() - t0
    card = model_card(
        "Interaction network (interactability map, pull proposals, critic)",
        "PointNeXt-style backbone (plain PyTorch, CPU) with the paper's three decoders, trained on "
        + ("rule labels (the paper's physics rule, zeroed where the suction cup cannot seal)" if config.labels == "rule"
           else "Where2Act-style labels (pulls executed in Drake by a free-floating cup)")
        + " of noisy scans of the project's generated objects.",
        {"data": f"{len(train_files)} training objects ({len(tr)} states: rest and parts masked out), "
                 f"{len(val_files)} held-out training-split objects for validation; `drake-recon data interaction`",
         "labels": "the paper's rule with the cup's sealability" if config.labels == "rule" else
                   "Where2Act-style: executed pulls of a free-floating cup in Drake, success 0/1",
         "command": f"drake-recon train interaction --data {config.data} --labels {config.labels} --out {shown(out)} "
                    f"--epochs-critic {config.epochs_critic} --epochs-joint {config.epochs_joint}"
                    + (f" --init {shown(Path(config.init))} --lr {config.lr:g}" if config.init else "")
                    + oversample_option(config.oversample),
         **({"continued_from": lineage(config.init, before)} if config.init else {}),
         "oversampled": ", ".join(f"{c} x{k}" for c, k in config.oversample) or "none",
         "loss_weights": "critic 1, proposal 1, interactability 50",
         "interactability_target": "the critic's mean around the proposal (the paper's)" if map_target == "critic"
                                   else "the best labelled pull at the point"},
        net, config, history, wall, log_path)
    say(f"{publish(net, out, card)} after {wall / 60:.1f} min")
    return card
