"""What a reconstruction is measured against: the object's ground truth, used only for figures.

The loop never imports this module's answers into its decisions (the oracle mode excepted,
which says so). ``Truth`` holds the parts' true surfaces at rest, the scans' true labels
(looked up by point, since the loop's clouds are subsets and merges of its scans), and the
interior samples that interior coverage is judged on, each marked revealable (a camera sees it once
one part stands open) or sealed. Figures follow DESIGN.md section 5
(object's normalised frame, CD x1e3, EMD x1e2, 2,048 samples).
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from drake_recon.metrics import chamfer, emd, floor_draw
from drake_recon.objects.ground_truth import GroundTruth
from perception.meshing import surface_samples
from perception.sampling import farthest_point_indices
from perception.scanning import Scan, Scanner

EVAL_POINTS = 2048  # samples per part for CD and EMD
COVERAGE_RADIUS = 0.01  # normalised units: an interior sample this close to the reconstruction is covered
COVERAGE_SPACING = 0.003  # normalised units between the reconstruction's samples
SURFACE_POINTS = 8192  # samples of each true part surface


class Truth:
    def __init__(self, gt: GroundTruth, object_dir, scanner: Scanner, seed: int = 0):
        """``scanner`` is a free-camera scanner of the object with its visibility dome prepared."""
        self.gt = gt
        self.world = scanner.world  # the object alone, for posing the truth
        self.T_NW = gt.T_NW_matrix
        self.rng = np.random.default_rng(seed)
        context = scanner.world.diagram.CreateDefaultContext()  # every part at rest
        poses = scanner.world.link_poses(context)
        self.meshes = []
        for part, X_WL in zip(gt.parts, poses):
            mesh = trimesh.util.concatenate([trimesh.load(f"{object_dir}/{m}", force="mesh") for m in part.meshes])
            self.meshes.append(mesh.apply_transform(X_WL))
        self.surfaces, normals, interior = [], [], []
        for k, mesh in enumerate(self.meshes):
            points, faces = trimesh.sample.sample_surface(mesh, SURFACE_POINTS, seed=int(self.rng.integers(2**31)))
            self.surfaces.append(np.asarray(points))
            normals.append(mesh.face_normals[faces])
            interior.append(scanner.interior_flags(context, points, np.full(len(points), k), normals[-1]))
        self.interior = interior  # per part: which surface samples no camera sees at rest
        # Per part, which of its interior samples the dome sees once one part stands open to its limit (with the part
        # it lies behind); the rest are sealed: no opening shows them (an underside, a closed compartment's inside).
        self.revealable = [np.zeros(int(f.sum()), bool) for f in interior]
        for part in gt.moving_parts:
            opened = scanner.world.diagram.CreateDefaultContext()
            scanner.world.set_open_fractions(opened, {part.name: 1.0} | ({part.behind: 1.0} if part.behind else {}))
            dome = scanner.dome_visibility(opened)
            for k, f in enumerate(interior):
                self.revealable[k] |= ~scanner.interior_flags(context, self.surfaces[k][f], np.full(int(f.sum()), k), normals[k][f], dome)
        self._labelled: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # points, part ids, interior flags per scan
        self._tree = self._all = None  # built on the first lookup after a scan is added

    # --- labels of the loop's clouds ----------------------------------------------------------
    def add_scan(self, scan: Scan) -> None:
        self._labelled.append((np.asarray(scan.points, float), scan.part_ids.astype(int), scan.interior.astype(bool)))
        self._tree = None

    def labels(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True part ids and interior flags of points taken from the scans added so far."""
        if self._tree is None:
            self._all = [np.concatenate(a) for a in zip(*self._labelled)]
            self._tree = cKDTree(self._all[0])
        _, idx = self._tree.query(np.asarray(points, float))
        return self._all[1][idx], self._all[2][idx]

    # --- surfaces -------------------------------------------------------------------------------
    def norm(self, points_world: np.ndarray) -> np.ndarray:
        return np.asarray(points_world, float) @ self.T_NW[:3, :3].T + self.T_NW[:3, 3]

    def surface_errors(self, part: int, completed: np.ndarray | None, mesh: trimesh.Trimesh | None) -> dict:
        """E_comp and E_recon of one part (world-frame cloud and mesh), with the CD and EMD floors: what two
        draws of the true surface that share no sample score against each other, below which neither figure can go."""
        truth = self.norm(self.surfaces[part])
        first = self.rng.choice(len(truth), EVAL_POINTS, replace=False)
        gt, other = truth[first], truth[floor_draw(len(truth), first, EVAL_POINTS, self.rng)]
        out = {"cd_floor": chamfer(other, gt) * 1e3, "emd_floor": emd(other, gt) * 1e2}
        if completed is not None and len(completed) >= EVAL_POINTS:
            pred = self.norm(completed)[farthest_point_indices(completed, EVAL_POINTS, self.rng)]
            out |= {"E_comp_cd": chamfer(pred, gt) * 1e3, "E_comp_emd": emd(pred, gt) * 1e2}
        if mesh is not None:
            samples = self.norm(surface_samples(mesh, EVAL_POINTS, seed=int(self.rng.integers(2**31))))
            out |= {"E_recon_cd": chamfer(samples, gt) * 1e3, "E_recon_emd": emd(samples, gt) * 1e2}
        return out

    def interior_coverage(self, meshes: list[trimesh.Trimesh]) -> float:
        """Share of the true interior samples within COVERAGE_RADIUS of the reconstructed meshes."""
        return self.coverage_figures(meshes)["interior_coverage"]

    def coverage_figures(self, meshes: list[trimesh.Trimesh]) -> dict:
        """Interior coverage, and its two shares: of the interior an opening reveals, and of the sealed rest."""
        covered = np.concatenate(self.interior_covered(meshes))
        revealable = np.concatenate(self.revealable)
        return {"interior_coverage": _share(covered), "interior_coverage_revealable": _share(covered[revealable]),
                "interior_coverage_sealed": _share(covered[~revealable]), "interior_revealable_share": _share(revealable)}

    def interior_covered(self, meshes: list[trimesh.Trimesh]) -> list[np.ndarray]:
        """Per part, which of its interior samples (``surfaces[k][interior[k]]``) lie within COVERAGE_RADIUS of the meshes."""
        if not meshes:
            return [np.zeros(int(f.sum()), bool) for f in self.interior]
        # Dense enough that the samples' spacing stays well under the radius.
        scale2 = self.gt.scale_norm ** 2
        recon = self.norm(np.concatenate([surface_samples(m, int(np.clip(m.area * scale2 / COVERAGE_SPACING**2, 1000, 500_000)), seed=k)
                                          for k, m in enumerate(meshes)]))
        tree = cKDTree(recon)
        return [np.isfinite(tree.query(self.norm(s[f]), distance_upper_bound=COVERAGE_RADIUS)[0]) for s, f in zip(self.surfaces, self.interior)]


def _share(flags: np.ndarray) -> float:
    return float(np.mean(flags)) if len(flags) else float("nan")
