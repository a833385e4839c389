"""Where an object comes from: the generator, an imported URDF/SDF, or an object folder."""

from __future__ import annotations

import dataclasses as dc
import warnings
from pathlib import Path

from drake_recon.errors import InputError
from drake_recon.objects.categories import generate, split_of
from drake_recon.objects.export import JSON_NAME, SDF_NAME, write_object
from drake_recon.objects.ground_truth import GroundTruth
from drake_recon.objects.importer import import_object

# The demo's embedded default object: a storage cabinet with a drawer over a door,
# contents behind the door (a training seed, so never part of a test figure).
DEMO_OBJECT = ("storage", 4)


@dc.dataclass
class ObjectSource:
    category: str | None = None
    seed: int | None = None
    variant: str = "default"
    path: str | None = None  # a URDF/SDF file, or a folder written by `generate`
    height: float | None = None
    up: str = "z"
    front: str | None = None  # None: "-x" for PartNet-Mobility's mobility.urdf, else "+x"

    def describe(self) -> str:
        if self.path:
            return str(self.path)
        return f"{self.category} seed {self.seed}" + ("" if self.variant == "default" else f" ({self.variant})")

    def materialise(self, out: Path) -> tuple[Path, GroundTruth]:
        """Write (or find) the object folder; return it with its ground truth."""
        if self.path is None:
            if self.category is None or self.seed is None:
                raise InputError("give --category and --seed, or --object PATH")
            gt = write_object(generate(self.category, self.seed, self.variant), out, split=split_of(self.seed))
            return out, gt
        p = Path(self.path)
        if p.is_dir():
            if not (p / SDF_NAME).is_file() or not (p / JSON_NAME).is_file():
                raise InputError(f"{p} is a folder without {SDF_NAME} and {JSON_NAME}")
            return p, GroundTruth.load(p / JSON_NAME)
        front = self.front or ("-x" if p.name == "mobility.urdf" else "+x")
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            obj = import_object(p, height=self.height, category=self.category, up=self.up, front=front)
        for w in caught:
            print(f"drake-recon: warning: {w.message}")
        return out, write_object(obj, out)
