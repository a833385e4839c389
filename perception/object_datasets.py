"""Datasets of generated objects, one ``.npz`` per object: built in worker processes, resumable.

Each file is written atomically (a ``.part.npz`` renamed into place), so a killed build
resumes at the first missing object; ``settings.json`` holds the settings that shape each
object's arrays, so that a model card can name them and a resume cannot mix two. The
interaction, segmentation and completion data all go through here; each supplies
``make(category, seed, config) -> arrays``.
"""

from __future__ import annotations

import contextlib
import dataclasses as dc
import json
import multiprocessing
import sys
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
from tqdm import tqdm

from drake_recon.errors import InputError
from drake_recon.objects.categories import CATEGORIES, generate, seeds_of, split_of
from drake_recon.objects.export import write_object
from drake_recon.objects.ground_truth import GroundTruth
from drake_recon.world import Scenario, World, build_world
from perception.scanning import Scanner


@contextlib.contextmanager
def generated(category: str, seed: int) -> Iterator[tuple[Path, GroundTruth, World, Scanner]]:
    """A generated object written to a temporary folder, its world and a free-camera scanner."""
    with tempfile.TemporaryDirectory(prefix=f"{category}_{seed}_") as tmp:
        gt = write_object(generate(category, seed), Path(tmp), split=split_of(seed))
        world = build_world(Scenario(object_dir=tmp))
        yield Path(tmp), gt, world, Scanner(world)


def object_of(path: Path) -> tuple[str, int]:
    """The (category, seed) a dataset file is named after (``CATEGORY_SEED.npz``)."""
    category, seed = path.stem.rsplit("_", 1)
    return category, int(seed)


def _build_one(job) -> str:
    make, category, seed, out, config = job
    target = Path(out) / f"{category}_{seed}.npz"
    arrays = make(category, seed, config)
    partial = target.with_name(target.stem + ".part.npz")
    np.savez_compressed(partial, **arrays)
    partial.replace(target)
    return target.name


def build_per_object(out: Path, make: Callable, config, split: str, per_category: int, workers: int, desc: str) -> list[Path]:
    """Write (or complete) one file per object of ``split`` under ``out``; returns all of them.

    ``make`` must be a module-level function (the workers are spawned and unpickle it)."""
    out.mkdir(parents=True, exist_ok=True)
    # Through JSON, so that tuples compare with the lists read back.
    settings = json.loads(json.dumps({k: v for k, v in dc.asdict(config).items() if k not in ("workers", "per_category")}))
    stored = data_settings(out)
    if stored is not None and stored != settings:
        raise InputError(f"{out} was built with {stored}, not {settings}: give another --out")
    (out / "settings.json").write_text(json.dumps(settings, indent=1))
    jobs = [(make, c, s, str(out), config) for c in CATEGORIES for s in seeds_of(split, per_category)]
    todo = [j for j in jobs if not (out / f"{j[1]}_{j[2]}.npz").is_file()]
    if len(todo) < len(jobs):
        print(f"[data] resuming: {len(jobs) - len(todo)} of {len(jobs)} objects already built in {out}", file=sys.stderr)
    if todo:
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            for _ in tqdm(pool.imap_unordered(_build_one, todo), total=len(todo), desc=desc, unit="object", file=sys.stderr):
                pass
    return [out / f"{c}_{s}.npz" for _, c, s, *_ in jobs]


def data_settings(data: Path) -> dict | None:
    """The settings a dataset was built with (None for one built before they were kept)."""
    path = Path(data) / "settings.json"
    return json.loads(path.read_text()) if path.is_file() else None


def split_files(data: Path, val_share: float, kind: str) -> tuple[list[Path], list[Path]]:
    """The dataset's files, split by object: the last ``val_share`` of each category's seeds for validation."""
    files = sorted(p for p in data.glob("*.npz") if not p.name.endswith(".part.npz"))
    if not files:
        raise InputError(f"no training data in {data}: run `drake-recon data {kind} --out {data}`")
    by_cat: dict[str, list[Path]] = {}
    for f in files:
        by_cat.setdefault(object_of(f)[0], []).append(f)
    train, val = [], []
    for fs in by_cat.values():
        fs.sort(key=lambda f: object_of(f)[1])
        n_val = max(1, round(val_share * len(fs))) if len(fs) > 1 else 0
        train += fs[:len(fs) - n_val]
        val += fs[len(fs) - n_val:]
    return train, val
