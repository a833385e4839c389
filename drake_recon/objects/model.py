"""The articulated object as typed values: primitives, joints, parts, the object.

All geometry is stored in the *object frame* at rest (x toward the object's front,
z up, the floor at z = 0); the SDF writer moves it into link frames.
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np
import trimesh

@dc.dataclass(frozen=True)
class Box:
    center: tuple[float, float, float]
    size: tuple[float, float, float]

    def mesh(self) -> trimesh.Trimesh:
        return trimesh.creation.box(extents=self.size, transform=_translation(self.center))


@dc.dataclass(frozen=True)
class Cylinder:
    center: tuple[float, float, float]
    radius: float
    length: float
    axis: str  # "x", "y" or "z"

    def rotation(self) -> np.ndarray:
        """Rotation taking the cylinder's own z axis onto ``axis``."""
        if self.axis == "z":
            return np.eye(3)
        if self.axis == "x":
            return trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0])[:3, :3]
        return trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0])[:3, :3]

    def mesh(self) -> trimesh.Trimesh:
        T = _translation(self.center)
        T[:3, :3] = self.rotation()
        return trimesh.creation.cylinder(radius=self.radius, height=self.length, sections=20, transform=T)


Primitive = Box | Cylinder


@dc.dataclass(frozen=True)
class Joint:
    type: str  # "revolute" or "prismatic"
    origin: tuple[float, float, float]  # a point on the axis, object frame
    axis: tuple[float, float, float]  # unit; positive motion opens the part
    lower: float
    upper: float
    damping: float  # N s/m or N m s/rad
    friction: float  # N or N m; recorded in the ground truth (Drake's SDF parser ignores it)
    spring: float = 0.0  # N m/rad about the closed position: a counterbalance for doors that fall open
    parent: str = "body"


@dc.dataclass
class Part:
    """One link. ``groups`` maps a visual name (e.g. "panel", "handle") to its primitives."""

    name: str
    kind: str
    groups: dict[str, list[Primitive]]
    color: tuple[float, float, float]
    joint: Joint | None = None
    meshes: dict[str, trimesh.Trimesh] | None = None  # imported parts carry meshes instead
    behind: str | None = None  # a part that must be opened first (the nested variant)

    @property
    def is_moving(self) -> bool:
        return self.joint is not None

    def group_meshes(self) -> dict[str, trimesh.Trimesh]:
        if self.meshes is not None:
            return self.meshes
        return {g: trimesh.util.concatenate([p.mesh() for p in prims]) for g, prims in self.groups.items() if prims}

    def mesh(self) -> trimesh.Trimesh:
        return trimesh.util.concatenate(list(self.group_meshes().values()))

    def primitives(self) -> list[Primitive]:
        return [p for prims in self.groups.values() for p in prims]


@dc.dataclass
class ArticulatedObject:
    category: str
    seed: int | None
    parts: list[Part]
    variant: str = "default"
    source: str = "generated"
    # Default placement in the world (4x4, object frame -> world), and the uniform scale
    # applied on import (1 for generated objects).
    X_WO: np.ndarray = dc.field(default_factory=lambda: np.eye(4))
    scale: float = 1.0
    # Imported objects: the source file's frame -> the object frame, rigid (the scale applies first).
    X_OS: np.ndarray = dc.field(default_factory=lambda: np.eye(4))

    def part(self, name: str) -> Part:
        for p in self.parts:
            if p.name == name:
                return p
        raise KeyError(name)

    @property
    def moving_parts(self) -> list[Part]:
        return [p for p in self.parts if p.is_moving]

    def bounds(self) -> np.ndarray:
        """Rest-state axis-aligned bounds in the object frame, shape (2, 3)."""
        return trimesh.util.concatenate([p.mesh() for p in self.parts]).bounds


def normalisation(bounds: np.ndarray) -> np.ndarray:
    """4x4 taking the box ``bounds`` uniformly into the unit box centred at (0.5, 0.5, 0.5)."""
    center = bounds.mean(axis=0)
    s = 1.0 / float(np.max(bounds[1] - bounds[0]))
    T = np.eye(4)
    T[:3, :3] *= s
    T[:3, 3] = 0.5 - s * center
    return T


def _translation(p) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = p
    return T
