"""The ground truth of an object (``object.json``): parts, joints, frames.

Joints are given in the world frame (the object at its default placement) and in the
paper's normalised frame (DESIGN.md section 3); ``T_NW`` maps world points to it.
"""

from __future__ import annotations

import dataclasses as dc
import json
from pathlib import Path

import numpy as np

from drake_recon.errors import InputError
from drake_recon.objects.model import ArticulatedObject, normalisation

FORMAT = "drake-recon-object/1"


@dc.dataclass
class JointTruth:
    name: str
    type: str
    parent: str
    origin_world: list[float]
    direction_world: list[float]
    origin_norm: list[float]
    direction_norm: list[float]
    lower: float
    upper: float
    range: float  # rad or m
    range_norm: float  # rad, or length in normalised units
    damping: float
    friction: float
    spring: float


@dc.dataclass
class PartTruth:
    name: str
    link: str
    kind: str
    meshes: list[str]  # relative to the object folder, in the link frame
    joint: JointTruth | None = None
    behind: str | None = None


@dc.dataclass
class GroundTruth:
    format: str
    category: str
    seed: int | None
    split: str | None
    variant: str
    source: str
    object_scale: float
    X_WO: list[list[float]]  # object frame -> world, the default placement
    T_NW: list[list[float]]  # world -> normalised frame
    bounds_world: list[list[float]]
    parts: list[PartTruth]
    X_OS: list[list[float]] = dc.field(default_factory=lambda: np.eye(4).tolist())  # source file -> object frame, scale excluded

    @property
    def source_pose_world(self) -> np.ndarray:
        """The source file's frame -> the world (4x4, scale excluded: points are scaled by object_scale first)."""
        return np.asarray(self.X_WO) @ np.asarray(self.X_OS)

    def part(self, name: str) -> PartTruth:
        for p in self.parts:
            if p.name == name:
                return p
        raise InputError(f"no part named {name!r}; the object has {', '.join(p.name for p in self.parts)}")

    @property
    def moving_parts(self) -> list[PartTruth]:
        return [p for p in self.parts if p.joint is not None]

    @property
    def body_index(self) -> int:
        """Index of the static body (the one part without a joint) in ``parts``."""
        return next(k for k, p in enumerate(self.parts) if p.joint is None)

    @property
    def T_NW_matrix(self) -> np.ndarray:
        return np.asarray(self.T_NW)

    @property
    def scale_norm(self) -> float:
        """Metres -> normalised units."""
        return float(np.linalg.norm(self.T_NW_matrix[:3, 0]))

    def to_norm(self, points_world: np.ndarray) -> np.ndarray:
        T = self.T_NW_matrix
        return points_world @ T[:3, :3].T + T[:3, 3]

    def save(self, path: Path) -> None:
        path.write_text(json.dumps(dc.asdict(self), indent=1) + "\n")

    @staticmethod
    def load(path: Path) -> "GroundTruth":
        try:
            d = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise InputError(f"cannot read ground truth {path}: {e}") from e
        if d.get("format") != FORMAT:
            raise InputError(f"{path} is not a drake-recon object.json (format {d.get('format')!r})")
        parts = [PartTruth(**{**p, "joint": JointTruth(**p["joint"]) if p["joint"] else None}) for p in d.pop("parts")]
        return GroundTruth(**d, parts=parts)


def ground_truth_of(obj: ArticulatedObject, mesh_files: dict[str, list[str]], split: str | None) -> GroundTruth:
    X_WO = np.asarray(obj.X_WO, float)
    T_NO = normalisation(obj.bounds())
    T_NW = T_NO @ np.linalg.inv(X_WO)
    s = float(T_NO[0, 0])
    corners = np.array(np.meshgrid(*obj.bounds().T)).reshape(3, -1).T
    cw = corners @ X_WO[:3, :3].T + X_WO[:3, 3]
    parts = []
    for p in obj.parts:
        jt = None
        if p.joint is not None:
            j = p.joint
            o_w = X_WO[:3, :3] @ np.asarray(j.origin) + X_WO[:3, 3]
            d_w = X_WO[:3, :3] @ np.asarray(j.axis)
            o_n = T_NW[:3, :3] @ o_w + T_NW[:3, 3]
            rng = j.upper - j.lower
            jt = JointTruth(name=f"{p.name}_joint", type=j.type, parent=j.parent, origin_world=_r(o_w), direction_world=_r(d_w),
                            origin_norm=_r(o_n), direction_norm=_r(d_w), lower=_f(j.lower), upper=_f(j.upper), range=_f(rng),
                            range_norm=_f(rng if j.type == "revolute" else rng * s), damping=_f(j.damping), friction=_f(j.friction),
                            spring=_f(j.spring))
        parts.append(PartTruth(name=p.name, link=p.name, kind=p.kind, meshes=mesh_files[p.name], joint=jt, behind=p.behind))
    return GroundTruth(format=FORMAT, category=obj.category, seed=obj.seed, split=split, variant=obj.variant, source=obj.source,
                       object_scale=_f(obj.scale), X_WO=[_r(r) for r in X_WO], T_NW=[_r(r) for r in T_NW],
                       bounds_world=[_r(cw.min(0)), _r(cw.max(0))], parts=parts, X_OS=[_r(r) for r in np.asarray(obj.X_OS, float)])


def _f(x) -> float:
    return round(float(x), 7)


def _r(v) -> list[float]:
    return [_f(x) + 0.0 for x in v]  # + 0.0 turns -0.0 into 0.0 for stable bytes
