"""Pictures a person looks at instead of reading arrays (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from perception.scanning import Scan, part_colors  # noqa: E402
from perception.segmentation_data import END_CLASSES  # noqa: E402


def scan_picture(scan: Scan, out: Path, title: str = "") -> None:
    """The cloud coloured by part from two front corners, interior points ringed in black.

    The second panel looks from the side the open parts swung toward, so the interior that
    the opening revealed faces the viewer.
    """
    p = scan.points_norm
    colors = part_colors(scan.part_ids)
    cams = scan.camera_poses[:, :3, 3] @ scan.T_NW[:3, :3].T + scan.T_NW[:3, 3]
    front = cams[0] - 0.5
    az_front = np.degrees(np.arctan2(front[1], front[0]))
    fig = plt.figure(figsize=(12, 6))
    for k, (daz, elev) in enumerate([(-35, 25), (35, 35)]):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        ax.scatter(p[:, 0], p[:, 1], p[:, 2], c=colors, s=2, depthshade=False, linewidths=0)
        if scan.interior.any():
            q = p[scan.interior]
            ax.scatter(q[:, 0], q[:, 1], q[:, 2], facecolors="none", edgecolors="k", s=6, linewidths=0.3)
        ax.view_init(elev=elev, azim=az_front + daz)
        lo, hi = np.minimum(p.min(0), 0.0), np.maximum(p.max(0), 1.0)  # an opened part leaves the rest box
        half = (hi - lo).max() / 2
        mid = (lo + hi) / 2
        ax.set_box_aspect((1, 1, 1))
        ax.set_xlim(mid[0] - half, mid[0] + half), ax.set_ylim(mid[1] - half, mid[1] + half), ax.set_zlim(mid[2] - half, mid[2] + half)
        ax.set_xlabel("x"), ax.set_ylabel("y"), ax.set_zlabel("z")
    handles = [plt.Line2D([], [], ls="", marker="o", color=part_colors(np.array([i]))[0], label=n)
               for i, n in enumerate(scan.part_names)]
    handles.append(plt.Line2D([], [], ls="", marker="o", mfc="none", mec="k", label=f"interior ({int(scan.interior.sum())} pts)"))
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 6), frameon=False)
    opened = ", ".join(f"{k}={v:.2f}" for k, v in scan.joint_positions.items() if abs(v) > 1e-6) or "all parts closed"
    fig.suptitle(f"{title}  ({len(p)} points, normalised frame; {opened})")
    fig.tight_layout(rect=(0, 0.06, 1, 0.95))
    fig.savefig(out, dpi=110)
    plt.close(fig)


def interactability_picture(points_norm: np.ndarray, I: np.ndarray, point: np.ndarray | None, direction: np.ndarray | None,
                            eye: np.ndarray, out: Path, title: str = "") -> None:
    """The cloud coloured by interactability, the chosen action (if any) drawn as an arrow, from either
    side of ``eye`` (the first scan view, normalised frame)."""
    fig = plt.figure(figsize=(12, 6))
    order = np.argsort(I)  # hot points drawn last, on top
    p = points_norm[order]
    for k, daz in enumerate((-35, 35)):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        sc = ax.scatter(p[:, 0], p[:, 1], p[:, 2], c=I[order], cmap="inferno", vmin=0, vmax=1, s=2, depthshade=False, linewidths=0)
        if point is not None:
            ax.quiver(*point, *(0.25 * np.asarray(direction)), color="cyan", linewidth=2.5, arrow_length_ratio=0.25)
            ax.scatter(*point, color="cyan", s=40)
        ax.view_init(elev=25, azim=np.degrees(np.arctan2(eye[1] - 0.5, eye[0] - 0.5)) + daz)
        ax.set_box_aspect((1, 1, 1))
        ax.set_xlim(0, 1), ax.set_ylim(0, 1), ax.set_zlim(0, 1)
        ax.set_xlabel("x"), ax.set_ylabel("y"), ax.set_zlabel("z")
    fig.colorbar(sc, ax=fig.axes, shrink=0.6, label="interactability I")
    fig.suptitle(f"{title}  (arrow: chosen point and pull direction)" if point is not None else title)
    fig.savefig(out, dpi=110)
    plt.close(fig)


SEGMENT_COLORS = np.array([[0.70, 0.70, 0.70], [0.12, 0.47, 0.71], [0.95, 0.45, 0.05]])  # static, moving, revealed interior


def segmentation_picture(xyz0: np.ndarray, xyz1: np.ndarray, predicted: tuple, truth: tuple, eye: np.ndarray, out: Path,
                         title: str = "") -> None:
    """Both scans coloured by label, prediction beside ground truth (normalised frame; ``eye``: the first view)."""
    fig = plt.figure(figsize=(12, 11))
    panels = [(xyz0, predicted[0], "C0 predicted"), (xyz0, truth[0], "C0 ground truth"),
              (xyz1, predicted[1], "C1 predicted"), (xyz1, truth[1], "C1 ground truth")]
    for k, (p, labels, name) in enumerate(panels):
        ax = fig.add_subplot(2, 2, k + 1, projection="3d")
        ax.scatter(p[:, 0], p[:, 1], p[:, 2], c=SEGMENT_COLORS[labels], s=2, depthshade=False, linewidths=0)
        ax.view_init(elev=25, azim=np.degrees(np.arctan2(eye[1] - 0.5, eye[0] - 0.5)) - 30)
        ax.set_box_aspect((1, 1, 1))
        ax.set_xlim(-0.1, 1.1), ax.set_ylim(-0.1, 1.1), ax.set_zlim(-0.1, 1.1)
        wrong = f", {np.count_nonzero(labels != truth[k // 2])} points differ" if k % 2 == 0 else ""
        ax.set_title(f"{name}{wrong}")
    handles = [plt.Line2D([], [], ls="", marker="o", color=c, label=n) for c, n in zip(SEGMENT_COLORS, END_CLASSES)]
    fig.legend(handles=handles, loc="lower center", ncol=3, frameon=False)
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.04, 1, 0.96))
    fig.savefig(out, dpi=100)
    plt.close(fig)


def _cloud_axes(ax, p: np.ndarray, color, title: str) -> None:
    ax.scatter(p[:, 0], p[:, 1], p[:, 2], c=color, s=1.5, depthshade=False, linewidths=0)
    _equal_axes(ax, p, title)


def _equal_axes(ax, p: np.ndarray, title: str) -> None:
    lo, hi = p.min(0), p.max(0)
    half, mid = (hi - lo).max() / 2 + 1e-3, (lo + hi) / 2
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlim(mid[0] - half, mid[0] + half), ax.set_ylim(mid[1] - half, mid[1] + half), ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.view_init(elev=25, azim=-30)
    ax.set_title(title)


def completion_picture(partial: np.ndarray, completed: np.ndarray, truth: np.ndarray, out: Path, title: str = "") -> None:
    """Partial input, completed cloud and ground truth of one part, side by side (object's normalised frame)."""
    fig = plt.figure(figsize=(15, 5.5))
    for k, (p, color, name) in enumerate([(partial, "tab:gray", f"partial input ({len(partial)} points)"),
                                          (completed, "tab:blue", f"completed ({len(completed)} points)"),
                                          (truth, "tab:green", "ground truth surface")]):
        _cloud_axes(fig.add_subplot(1, 3, k + 1, projection="3d"), p, color, name)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


def mesh_error_picture(mesh, truth: np.ndarray, out: Path, title: str = "") -> None:
    """The mesh, and the mesh coloured by each face's distance to the ground-truth surface (the paper's error map)."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection
    from scipy.spatial import cKDTree

    tris = mesh.vertices[mesh.faces]
    err, _ = cKDTree(truth).query(tris.mean(1))
    fig = plt.figure(figsize=(12, 6))
    for k, (colors, name) in enumerate([(None, f"mesh ({len(mesh.faces)} triangles)"), (err, "distance to the truth")]):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        poly = Poly3DCollection(tris, linewidths=0)
        if colors is None:
            poly.set_facecolor((0.6, 0.7, 0.85))
        else:
            poly.set_array(colors)
            poly.set_cmap("magma")
            poly.set_clim(0, max(float(np.quantile(colors, 0.98)), 1e-4))
            fig.colorbar(poly, ax=ax, shrink=0.6, label="normalised units")
        ax.add_collection3d(poly)
        _equal_axes(ax, mesh.vertices, name)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


def model_picture(meshes: list, axes: list[tuple[np.ndarray, np.ndarray, str]], out: Path, title: str = "") -> None:
    """The final model: every part's mesh in its own colour, each fitted joint axis drawn through its
    origin (solid for revolute, dashed for prismatic)."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    fig = plt.figure(figsize=(7, 7))
    ax = fig.add_subplot(projection="3d")
    colors = part_colors(np.arange(len(meshes)))
    for mesh, color in zip(meshes, colors):
        ax.add_collection3d(Poly3DCollection(mesh.vertices[mesh.faces], facecolor=(*color, 0.55), linewidths=0))
    every = np.concatenate([m.vertices for m in meshes])
    size = float(np.ptp(every, axis=0).max())
    for (origin, direction, kind), color in zip(axes, colors[1:]):
        ends = np.stack([origin - 0.4 * size * direction, origin + 0.4 * size * direction])
        ax.plot(*ends.T, color="black", linestyle="-" if kind == "revolute" else "--", linewidth=2.5)
        ax.scatter(*origin, color=color, s=40, edgecolors="black")
    _equal_axes(ax, every, title or "final model with its joint axes")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


REACH_COLORS = ("#2ca02c", "#d62728", "#ff7f0e", "#9467bd", "#8c564b")  # as REASONS: reachable, no approach IK, cannot follow, effort, cannot press


def reach_picture(footprint: np.ndarray, maps: list, labels: list[str], out: Path, title: str = "") -> None:
    """Top view per action: the object's footprint (grey), the action point and its pull (black
    arrow), and every base pose of the grid coloured by its outcome (reasons in the legend)."""
    from planning.reachability import REASONS

    n = len(maps)
    cols = min(n, 3)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 4.8 * rows), squeeze=False)
    for ax, m, label in zip(axes.ravel(), maps, labels):
        ax.scatter(footprint[:, 0], footprint[:, 1], s=1, c="0.7")
        b = m.base.reshape(-1, 3)
        ax.scatter(b[:, 0], b[:, 1], c=[REACH_COLORS[k] for k in m.outcome.ravel()], s=28, marker="s")
        ax.annotate("", m.point[:2] + 0.3 * m.direction[:2], m.point[:2], arrowprops={"arrowstyle": "->", "lw": 2})
        ax.plot(*m.point[:2], "k*", ms=12)
        ax.set_aspect("equal")
        ax.set_title(f"{label}: {100 * m.reachable_share:.0f} % of poses, {m.seconds:.1f} s", fontsize=9)
        ax.set_xlabel("x (m)"), ax.set_ylabel("y (m)")
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    handles = [plt.Line2D([], [], marker="s", ls="", color=c, label=r) for c, r in zip(REACH_COLORS, REASONS)]
    fig.legend(handles=handles, loc="lower center", ncol=len(REASONS), fontsize=9)
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.05, 1, 0.95))
    fig.savefig(out, dpi=110)
    plt.close(fig)


def reach_points_picture(points: np.ndarray, shares: np.ndarray, cloud: np.ndarray, out: Path, title: str = "") -> None:
    """Front view of the object with every studied action point coloured by the share of base poses that reach it."""
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.scatter(cloud[:, 1], cloud[:, 2], s=1, c="0.75")
    sc = ax.scatter(points[:, 1], points[:, 2], c=shares, cmap="viridis", vmin=0, vmax=1, s=90, edgecolors="k")
    fig.colorbar(sc, ax=ax, label="share of base poses that reach it")
    ax.set_aspect("equal"), ax.set_xlabel("y (m)"), ax.set_ylabel("z (m)")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def reach_sweep_picture(heights: np.ndarray, distances: np.ndarray, outcome: np.ndarray, margin: np.ndarray, out: Path,
                        title: str = "") -> None:
    """The sweep: action height x base distance, coloured by outcome, the effort margin written where reached."""
    from matplotlib.colors import ListedColormap

    from planning.reachability import REASONS

    fig, ax = plt.subplots(figsize=(1.0 + 0.55 * len(distances), 1.5 + 0.4 * len(heights)))
    ax.imshow(outcome, origin="lower", cmap=ListedColormap(REACH_COLORS), vmin=-0.5, vmax=len(REASONS) - 0.5, aspect="auto")
    for i in range(len(heights)):
        for j in range(len(distances)):
            if outcome[i, j] == 0:
                ax.text(j, i, f"{margin[i, j]:.2f}", ha="center", va="center", fontsize=6)
    ax.set_xticks(range(len(distances)), [f"{d:.1f}" for d in distances], fontsize=7)
    ax.set_yticks(range(len(heights)), [f"{h:.2f}" for h in heights], fontsize=7)
    ax.set_xlabel("base distance behind the point (m)"), ax.set_ylabel("action point height (m)")
    handles = [plt.Line2D([], [], marker="s", ls="", color=c, label=r) for c, r in zip(REACH_COLORS, REASONS)]
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2, fontsize=7)
    ax.set_title(title + "\n(numbers: effort margin, 1 - max |tau| / limit)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
