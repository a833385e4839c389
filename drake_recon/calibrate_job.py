"""T_a calibrated on the robot's own scans.

The interaction network learns from free-camera scans; the loop judges the map on the C0 that
the Fetch takes with its head camera (its side views registered with what the localisation
leaves, its own body filtered out), where the map peaks lower: at the T_a calibrated on
free-camera scans (0.6) the loop stopped before the first pull on 6 of 21 test objects. Here
the robot scans the held-out objects of the training split (the card's validation objects,
never a test object), the states are built and labelled as the training data is
(``labelled_states``: rest, and parts masked out as the loop masks them), and
T_a is chosen by the training's own criterion (``calibrate_T_a``). The result goes into the
model card, which the loop reads (``InteractionNet.T_a``).
"""

from __future__ import annotations

import multiprocessing
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from drake_recon.errors import InputError
from drake_recon.objects.categories import CATEGORIES, seeds_of
from drake_recon.objects.source import ObjectSource
from drake_recon.world import Scenario, build_world
from perception.interaction_data import InteractionDataConfig, labelled_states, scan_frame
from perception.interaction_net import InteractionNet
from perception.scanning import Scanner
from perception.train_interaction import TrainConfig, calibrate_T_a, is_live, termination_correct
from perception.weights import publish
from planning.executive import Executive
from planning.scene import PlanningScene

WORKERS = 2


def robot_states(job: tuple[str, int, str]) -> list[tuple[np.ndarray, np.ndarray, bool]]:
    """One held-out object: the robot's C0 and the masked states, as (normalised points, normals, live)."""
    category, seed, work = job
    object_dir, gt = ObjectSource(category=category, seed=seed).materialise(Path(work) / f"{category}_{seed}")
    free_world = build_world(Scenario(object_dir=str(object_dir)))
    free = Scanner(free_world)
    world = build_world(Scenario.with_robot(object_dir))
    rng = np.random.default_rng([CATEGORIES.index(category), seed, 11])
    c0 = Executive(world, PlanningScene(world), Scanner(world, dome=free.prepare_ground_truth()), rng).scan_object().for_interaction
    T_NS = scan_frame(c0.points)  # as the loop normalises the network's input
    return [(pts @ T_NS[:3, :3].T + T_NS[:3, 3], nrm, is_live(scores))
            for pts, nrm, _, _, scores in labelled_states(c0, gt, rng, InteractionDataConfig())]


def held_out_seeds(per_category: int) -> list[int]:
    """The seeds the interaction training held out for its card (``split_files``: the last share of its data's seeds)."""
    seeds = seeds_of("train", InteractionDataConfig().per_category)
    held = seeds[len(seeds) - max(1, round(TrainConfig().val_share * len(seeds))):]
    if not 1 <= per_category <= len(held):
        raise InputError(f"--per-category must be 1 to {len(held)}: the training held out {len(held)} objects per category")
    return held[:per_category]


def calibrate_interaction(models: list[Path], per_category: int, work: Path, quiet: bool = False) -> dict[str, dict]:
    """Robot scans of the held-out objects -> each model's T_a, written into its card; returns the figures."""
    say = (lambda *_: None) if quiet else (lambda m: print(f"[calibrate] {m}", file=sys.stderr, flush=True))
    nets = {m: InteractionNet.load(m) for m in models}  # fail before the minutes of scanning
    jobs = [(c, s, str(work)) for c in CATEGORIES for s in held_out_seeds(per_category)]
    say(f"the Fetch scans {len(jobs)} held-out training objects with its head camera ({WORKERS} workers)")
    t0 = time.perf_counter()
    with multiprocessing.get_context("spawn").Pool(WORKERS) as pool:
        states = [s for batch in tqdm(pool.imap(robot_states, jobs), total=len(jobs), desc="robot scans", unit="object",
                                      file=sys.stderr, disable=quiet) for s in batch]
    minutes = (time.perf_counter() - t0) / 60
    live = [lv for _, _, lv in states]
    out = {}
    for model, net in nets.items():
        maps = [net.predict(p, n)[0] for p, n, _ in states]
        T_a, correct = calibrate_T_a(maps, live)
        before = net.card["metrics"].get("T_a_calibrated")
        figures = {"T_a_robot": T_a, "termination_correct_robot": correct,
                   "termination_correct_robot_at_free_camera_T_a": termination_correct(maps, live, before) if before else float("nan"),
                   "robot_states": len(states), "robot_states_live": int(sum(live))}
        card = net.card
        card["metrics"].update(figures)
        card["facts"]["T_a_robot"] = (f"calibrated on the Fetch's own head-camera C0 of {len(jobs)} held-out training objects "
                                      f"({len(states)} states, {minutes:.1f} min of scanning): `drake-recon calibrate interaction "
                                      f"--per-category {per_category}`")
        say(f"{model.name}: T_a {T_a:.2f} on the robot's scans (termination right on {correct:.2f} of {len(states)} states; "
            f"{figures['termination_correct_robot_at_free_camera_T_a']:.2f} at the free-camera T_a {before}); {publish(net, model, card)}")
        out[str(model)] = figures
    return out
