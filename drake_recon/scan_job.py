"""The scan job behind `drake-recon scan`."""

from __future__ import annotations

import dataclasses as dc
import time
from pathlib import Path

import numpy as np

from drake_recon.config import ScanConfig
from drake_recon.objects.source import ObjectSource
from drake_recon.pictures import scan_picture
from drake_recon.world import Scenario, World, build_world
from perception.scanning import Scan, Scanner


def open_world(source: ObjectSource, out: Path, scan_config: ScanConfig | None = None) -> World:
    object_dir, _ = source.materialise(out / "object")
    return build_world(Scenario(object_dir=str(object_dir), scan=scan_config or ScanConfig()))


def scan_state(scanner: Scanner, fractions: dict[str, float], seed: int, n_points: int | None = None) -> Scan:
    context = scanner.world.diagram.CreateDefaultContext()
    scanner.world.set_open_fractions(context, fractions)
    return scanner.scan(context, np.random.default_rng(seed), n_points)


def write_scan(scan: Scan, out: Path, title: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    scan.save(out)
    scan_picture(scan, out / "scan.png", title)


def scan_object(source: ObjectSource, out: Path, fractions: dict[str, float], noise: bool = True, seed: int = 0,
                n_points: int = 8192) -> Scan:
    t0 = time.perf_counter()
    config = ScanConfig(n_points=n_points)
    config.noise = dc.replace(config.noise, enabled=noise)
    world = open_world(source, out, config)
    scanner = Scanner(world)
    scan = scan_state(scanner, fractions, seed)
    write_scan(scan, out, f"{source.describe()}")
    n_int = int(scan.interior.sum())
    print(f"scanned {source.describe()}: {len(scan.points)} points, {n_int} interior, noise {'on' if noise else 'off'} "
          f"[{time.perf_counter() - t0:.1f} s] -> {out / 'scan.npz'}, {out / 'scan.png'}")
    return scan
