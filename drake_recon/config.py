"""Every constant of the paper (Yan et al. 2023) and of the authors' release, in one place.

Names follow the paper's symbols so that the code reads like the method section.
Stage-specific settings (cameras, noise) are small typed dataclasses that YAML can fill
through ``pydrake.common.yaml.yaml_load_typed``.
"""


import dataclasses as dc
from pathlib import Path

# Shipped weights live in the repository's models/ (the package is installed editable).
MODELS_DIR = Path(__file__).resolve().parents[1] / "models"


@dc.dataclass(frozen=True)
class PaperConstants:
    T_a: float = 0.8  # interactability threshold of the termination rule
    T_c: int = 30  # termination: stop when Count(I > T_a) < T_c
    r: float = 0.05  # m; candidates this close to a failed pull are dropped
    press_depth: float = 0.01  # m; extra press along -pull direction to seal the cup
    rescan_period_s: float = 3.0  # t: rescan period during a pull
    stop_chamfer: float = 1.5e-3  # consecutive-scan Chamfer below this: the part stopped
    n_fit_samples: int = 20  # trajectory samples for the circle/line fit
    T_r: float = 1.0  # fitted circle radius above this (normalised units): prismatic
    n_points: int = 4096  # points per scan fed to the networks
    n_points_pair: int = 8192  # C0 + C_i concatenated for segmentation
    mu: float = 0.3  # friction coefficient of the interactability rule
    cone_half_angle_deg: float = 22.5  # pull directions sampled around the mean normal


PAPER = PaperConstants()
DOOR_CAP_DEG = 120.0  # a door counts as fully open at this angle (issue 8's opened fraction), and is opened no further


@dc.dataclass
class NoiseConfig:
    """Depth noise of a structured-light sensor: sigma(z) = sigma0 + k * z^2, plus dropout."""

    enabled: bool = True
    sigma0: float = 0.0005  # m
    k: float = 0.001  # 1/m
    dropout: float = 0.02  # share of valid pixels lost at random


@dc.dataclass
class CameraConfig:
    """The scanning camera; defaults are the Fetch head sensor (640x480, ~54 x 45 deg)."""

    width: int = 640
    height: int = 480
    fov_y_deg: float = 45.0
    near: float = 0.1
    far: float = 6.0


@dc.dataclass
class ScanConfig:
    camera: CameraConfig = dc.field(default_factory=CameraConfig)
    noise: NoiseConfig = dc.field(default_factory=NoiseConfig)
    first_view_distance: float = 2.6  # m from the object's placement, in front: the first look, where the robot starts
    first_view_height: float = 1.1  # m; about the Fetch head with the torso half up
    side_view_azimuth_deg: float = 45.0  # the two side views, either side of the front
    # A lifted part's opening faces up, which the front and side views see at a grazing angle (a trash can's bin: a
    # tenth of what its open lid reveals): its opened state takes one more view from above the object's front edge,
    # as high as the Fetch head reaches (1.06 m plus the torso's 0.386) and as near as its base stands off the front.
    # Off: the paper's scan, the opened state's like C0's.
    look_in: bool = True
    look_in_height: float = 1.4  # m
    look_in_standoff: float = 0.25  # m in front of the object's front face
    look_in_depth: float = 0.15  # m below the object's top, where the view aims
    view_margin: float = 1.35  # the front and side views' distance: the estimated box fills 1/margin of the view
    # The front view taken as near as view_margin allows, after a first look from where the robot stands (the
    # interaction network still takes the look's scan). Off: on the full bench it lost more than it gained (benchmarks/HISTORY.md, stop 39).
    near_front_view: bool = False
    normal_knn: int = 24
    n_points: int = 8192  # fixed count after farthest-point sampling
    raw_cap: int = 60000  # points kept (uniformly at random) before FPS, for speed
    # A scan point is "interior" when it lies farther than this from every surface point
    # that the visibility dome sees with all parts closed.
    interior_tolerance: float = 0.012  # m
