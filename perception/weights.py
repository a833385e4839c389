"""Shipped weights: one ``.pt`` per network holding its config, state and model card, and the card as Markdown."""

from __future__ import annotations

import csv
import dataclasses as dc
import json
import platform
from pathlib import Path

import numpy as np
import torch

from drake_recon.config import MODELS_DIR
from drake_recon.errors import InputError
from perception.backbone import BackboneConfig

MIN_POINTS = 64  # fewer points give a network nothing to work with
FRAME_SLACK = 0.25  # normalised points may stand this far outside the unit box (noise, a part left ajar)
OPENED_SLACK = 1.0  # ... and this far in a scan of an opened part: a door swings out by up to its own width


def save_weights(path: Path, config: dict, state: dict, card: dict) -> None:
    torch.save({"config": config, "state": state, "card": card}, path)


def load_weights(path: Path, train_command: str) -> dict:
    """The blob at ``path``, or a clear error naming the command that makes it."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"no weights at {path}: run `{train_command}`")
    return torch.load(path, map_location="cpu", weights_only=False)


def backbone_config(d: dict) -> BackboneConfig:
    """A BackboneConfig from its saved dict (YAML/JSON turn tuples into lists)."""
    return BackboneConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def shown(path: Path) -> str:
    """A path as a card shows it: relative to the repository when inside it (cards travel with the weights)."""
    try:
        return str(Path(path).resolve().relative_to(MODELS_DIR.parent))
    except ValueError:
        return str(path)


def oversample_option(oversample: tuple) -> str:
    """The training command's ``--oversample`` words for ((category, K), ...); none for none."""
    return " --oversample " + " ".join(f"{c}={k}" for c, k in oversample) if oversample else ""


def earlier_log(init: str, columns: list[str]) -> tuple[list[list[str]], int, int, float]:
    """The loss log of the weights a run goes on from, as rows of ``columns`` (blank where that log had none), and the
    epoch, step and wall time to go on from: a continued run's log holds the whole curve."""
    log = Path(init).with_suffix(".csv") if init else None
    rows = list(csv.DictReader(log.read_text().splitlines())) if log and log.is_file() else []
    if not rows:
        return [], 0, 0, 0.0
    return ([[row.get(k) or "" for k in columns] for row in rows], int(rows[-1]["epoch"]) + 1, int(rows[-1]["step"]),
            float(rows[-1]["wall_s"]))


def lineage(init: str, before: dict) -> str:
    """What a continued run went on from, back to the first training: a card that named only the last run lost the
    earlier ones' commands and times at the second fine-tune."""
    line = f"{shown(Path(init))}, trained by `{before.get('command', '?')}` ({before.get('training_time', '?')})"
    return f"{line}; that one continued from {before['continued_from']}" if "continued_from" in before else line


def model_card_markdown(card: dict) -> str:
    lines = [f"# {card['name']}", "", card["summary"], ""]
    lines += [f"- **{k}**: {v}" for k, v in card["facts"].items()]
    lines += ["", "## Validation (held-out training objects)", "", "| metric | value |", "|---|---|"]
    lines += [f"| {k} | {v:.4f} |" for k, v in card["metrics"].items()]
    lines += ["", "```json", json.dumps(card["config"], indent=1), "```", ""]
    return "\n".join(lines)


def check_cloud(points_norm: np.ndarray, normals: np.ndarray, network: str, slack: float = FRAME_SLACK) -> None:
    """Refuse what a network cannot judge, with the reason, instead of guessing."""
    p = np.asarray(points_norm)
    if p.ndim != 2 or p.shape[1] != 3 or np.shape(normals) != p.shape:
        raise InputError(f"the {network} takes (N, 3) points and normals, got {p.shape} and {np.shape(normals)}")
    if len(p) < MIN_POINTS:
        raise InputError(f"the cloud has {len(p)} points; the {network} needs at least {MIN_POINTS}")
    if not (np.isfinite(p).all() and np.isfinite(normals).all()):
        raise InputError("the cloud has NaN or infinite points or normals")
    if p.min() < -slack or p.max() > 1 + slack:
        raise InputError(f"the cloud spans {p.min():.2f}..{p.max():.2f}: not in the normalised frame (unit box at 0.5); "
                         "normalise it first (perception.interaction_data.scan_frame)")


def training_time(wall_s: float) -> str:
    return f"{wall_s / 60:.1f} min on {platform.processor() or platform.machine()} ({torch.get_num_threads()} threads, CPU)"


def model_card(name: str, summary: str, facts: dict, net, config, history: list[dict], wall_s: float, log_path: Path) -> dict:
    """The card every trainer writes: what, on which data, by which command, how long, and the last validation."""
    metrics = {k: v for k, v in (history[-1] if history else {}).items() if k not in ("phase", "epoch", "step")}
    facts = {**facts, "training_time": training_time(wall_s), "parameters": sum(p.numel() for p in net.parameters()),
             "log": shown(log_path)}
    return {"name": name, "summary": summary, "facts": facts, "metrics": metrics,
            "config": {"train": dc.asdict(config), "net": dc.asdict(net.config)}, "history": history}


def publish(net, out: Path, card: dict) -> str:
    """Write the weights (with the card inside) and the card as Markdown beside them; returns what to tell the user."""
    net.save(out, card)
    out.with_suffix(".md").write_text(model_card_markdown(card))
    return f"saved {out} ({out.stat().st_size / 1e6:.1f} MB) and its model card {out.with_suffix('.md')}"
