"""The `drake-recon` command line. Every subcommand turns bad input into one line and exit code 2."""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from drake_recon.config import MODELS_DIR
from drake_recon.errors import InputError


def _object_args(p: argparse.ArgumentParser, variant: bool = True) -> None:
    from drake_recon.objects.categories import CATEGORIES, VARIANTS
    from drake_recon.objects.importer import FRONTS

    g = p.add_argument_group("object (either --category/--seed or --object)")
    g.add_argument("--category", choices=CATEGORIES)
    g.add_argument("--seed", type=int)
    if variant:
        g.add_argument("--variant", choices=VARIANTS, default="default", help="storage only: sliding door or nested drawer")
    g.add_argument("--object", metavar="PATH", help="a URDF/SDF file (PartNet-Mobility's mobility.urdf too) or a generated object folder")
    g.add_argument("--height", type=float, help="imported objects: height in metres (default by --category, else 1)")
    g.add_argument("--up", choices=("z", "y"), default="z", help="imported objects: the file's up axis")
    g.add_argument("--front", choices=tuple(FRONTS), help="imported objects: the file's front axis (default -x for mobility.urdf, else +x)")


def _opening_arg(p: argparse.ArgumentParser) -> None:
    from planning.opening import OPENINGS

    p.add_argument("--opening", choices=OPENINGS, default=OPENINGS[0],
                   help="after the first pull: follow the fitted motion to the full opening (informed), or stop (the paper's single pull)")


def _source(args):
    from drake_recon.objects.source import ObjectSource

    if args.object is None and (args.category is None or args.seed is None):
        raise InputError("give --category C --seed N, or --object PATH")
    if args.object is not None and args.seed is not None:
        raise InputError("give either --category/--seed or --object, not both")
    return ObjectSource(category=args.category, seed=args.seed, variant=getattr(args, "variant", "default"), path=args.object,
                        height=args.height, up=args.up, front=args.front)


def cmd_generate(args) -> None:
    out = Path(args.out)
    t0 = time.perf_counter()
    src = _source(args)
    _, gt = src.materialise(out)
    moving = ", ".join(f"{p.name} ({p.kind}, {p.joint.type})" for p in gt.moving_parts) or "no movable part"
    print(f"wrote {out / 'object.sdf'}: {src.describe()}, {moving} [{time.perf_counter() - t0:.2f} s]")


def _parse_open(items: list[str]) -> dict[str, float]:
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            out[name] = float(value)
        except ValueError:
            sep = ""
        if not sep or not name:
            raise InputError(f"--open takes PART=FRACTION (e.g. door_0=1.0), got {item!r}")
    return out


def cmd_scan(args) -> None:
    from drake_recon.scan_job import scan_object

    scan_object(_source(args), Path(args.out), _parse_open(args.open), noise=not args.no_noise, seed=args.noise_seed,
                n_points=args.points)


def cmd_interact(args) -> None:
    from drake_recon.interact_job import interact
    from planning.opening import OpeningConfig

    interact(_source(args), Path(args.out), seed=args.noise_seed, replay=not args.no_replay, quiet=args.quiet, cup=args.cup,
             oracle=args.oracle, model=Path(args.model), opening=OpeningConfig(mode=args.opening))


def cmd_reach(args) -> None:
    from drake_recon.reach_job import reach

    reach(_source(args), Path(args.out), points_per_part=args.points_per_part, sweep=args.sweep, quiet=args.quiet)


def cmd_reconstruct(args) -> None:
    from drake_recon.reconstruct_job import reconstruct
    from drake_recon.reconstruction import ReconstructConfig
    from planning.opening import OpeningConfig

    reconstruct(_source(args), Path(args.out), seed=args.noise_seed, oracle=args.oracle, resume=args.resume, quiet=args.quiet,
                config=ReconstructConfig(mesher=args.mesher, replay=not args.no_replay, opening=OpeningConfig(mode=args.opening)))


def cmd_bench(args) -> None:
    from drake_recon.bench import run_bench

    run_bench(args.stage, args.split, args.per_category, Path(args.out), ray=args.ray)


def cmd_data(args) -> None:
    out = Path(args.out or f"data/{args.kind}")
    if args.kind == "interaction":
        from perception.interaction_data import InteractionDataConfig, build_dataset

        config = InteractionDataConfig(split=args.split, masked_states=args.masked_states, where2act_pulls=args.where2act_pulls,
                                       workers=args.workers, **_given(args, "per_category"))
    elif args.kind == "segmentation":
        from perception.segmentation_data import SegmentationDataConfig, build_dataset

        config = SegmentationDataConfig(split=args.split, workers=args.workers, **_given(args, "per_category", "near_stop_share"))
    else:
        from perception.completion_data import CompletionDataConfig, build_dataset

        config = CompletionDataConfig(split=args.split, workers=args.workers, **_given(args, "per_category"))
    files = build_dataset(out, config)
    print(f"{len(files)} objects in {out}")


def cmd_train(args) -> None:
    data = args.data or f"data/{args.kind}"
    if args.oversample and args.kind not in ("interaction", "segmentation"):
        raise InputError(f"--oversample is for interaction and segmentation, not {args.kind}")
    if args.kind == "interaction":
        from perception.train_interaction import TrainConfig, train

        train(TrainConfig(data=data, out=args.out or str(MODELS_DIR / "interaction.pt"), epochs_critic=args.epochs_critic,
                          epochs_joint=args.epochs_joint, batch=args.batch or 8, labels=args.labels,
                          interactability_target=args.map_target, seed=args.seed, init=args.init or "",
                          **_given(args, "lr", "threads"), **({"oversample": _draws(args.oversample)} if args.oversample else {})), quiet=args.quiet)
    elif args.kind == "segmentation":
        from perception.train_segmentation import SegTrainConfig, train

        train(SegTrainConfig(data=data, variant=args.variant, out=args.out or "", seed=args.seed, init=args.init or "",
                             **_given(args, "epochs", "batch", "threads", "start_weight", "lovasz_weight", "lr"),
                             **({"oversample": _draws(args.oversample)} if args.oversample else {})), quiet=args.quiet)
    elif args.kind == "completion":
        from perception.train_completion import CompletionTrainConfig, train

        train(CompletionTrainConfig(data=data, pairs=args.pairs, seed=args.seed, init=args.init or "",
                                    **_given(args, "out", "epochs", "batch", "threads", "lr")),
              quiet=args.quiet)
    else:
        from perception.train_meshing import MeshingTrainConfig, train

        train(MeshingTrainConfig(seed=args.seed, **_given(args, "out", "steps", "batch", "per_category", "threads")), quiet=args.quiet)


def cmd_calibrate(args) -> None:
    from drake_recon.calibrate_job import calibrate_interaction

    with tempfile.TemporaryDirectory(prefix="calibrate_") as work:
        calibrate_interaction([Path(m) for m in args.model], args.per_category, Path(work), quiet=args.quiet)


def _draws(pairs: list[str]) -> tuple:
    """``CATEGORY=K`` words -> the training config's ((category, K), ...)."""
    from drake_recon.objects.categories import CATEGORIES

    out = []
    for word in pairs:
        category, _, k = word.partition("=")
        if category not in CATEGORIES or not k.isdigit() or int(k) < 1:
            raise InputError(f"--oversample takes CATEGORY=K with a category of {', '.join(CATEGORIES)} and K >= 1, not {word!r}")
        out.append((category, int(k)))
    return tuple(out)


def _given(args, *names: str) -> dict:
    """The options the user set, so that the training configs keep their own defaults."""
    return {n: getattr(args, n) for n in names if getattr(args, n) is not None}


def cmd_demo(args) -> None:
    from drake_recon.reconstruct_job import demo

    demo(Path(args.out))


def build_parser() -> argparse.ArgumentParser:
    from perception.meshing import DEFAULT_MESHER, MESHERS

    parser = argparse.ArgumentParser(prog="drake-recon", description="Interaction-driven active 3D reconstruction on Drake")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("generate", help="write a procedural (or imported) articulated object: SDF, meshes, ground truth")
    _object_args(p)
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser("scan", help="scan an object (at rest, or with parts opened) from three views")
    _object_args(p)
    p.add_argument("--open", nargs="*", default=[], metavar="PART=FRACTION", help="open parts, 0 closed .. 1 fully open")
    p.add_argument("--no-noise", action="store_true", help="switch the depth noise model off")
    p.add_argument("--noise-seed", type=int, default=0)
    p.add_argument("--points", type=int, default=8192, help="points after farthest-point sampling")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_scan)

    p = sub.add_parser("interact", help="open every movable part with the Fetch and fit its joint")
    _object_args(p)
    p.add_argument("--oracle", action="store_true", help="choose the actions from ground truth (said in the output)")
    p.add_argument("--model", default=str(MODELS_DIR / "interaction.pt"), help="interaction network weights (without --oracle)")
    p.add_argument("--noise-seed", type=int, default=0, help="seed of the depth noise and the localisation error")
    p.add_argument("--no-replay", action="store_true", help="skip the Meshcat replay (replay.html)")
    p.add_argument("--cup", choices=("force", "constraint"), default="force",
                   help="suction model: SAP distance constraint or a spring LeafSystem (benchmarks/bench_cup_models.py)")
    _opening_arg(p)
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_interact)

    p = sub.add_parser("reach", help="where must the robot stand: maps of the base poses that reach each action (PNG, CSV)")
    _object_args(p)
    p.add_argument("--points-per-part", type=int, default=2, help="action points studied on each movable part")
    p.add_argument("--sweep", action="store_true", help="instead: action heights along the object's front x base distances")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_reach)

    p = sub.add_parser("reconstruct", help="the whole method: interact, segment, complete, mesh; writes the twin and report")
    _object_args(p)
    p.add_argument("--oracle", action="store_true", help="ground truth in the networks' place (upper bounds; said in the output)")
    p.add_argument("--resume", action="store_true", help="continue a run in --out that was stopped")
    p.add_argument("--mesher", choices=MESHERS, default=DEFAULT_MESHER)
    _opening_arg(p)
    p.add_argument("--noise-seed", type=int, default=0, help="seed of the depth noise and the localisation error")
    p.add_argument("--no-replay", action="store_true", help="skip the Meshcat replay (replay.html)")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_reconstruct)

    p = sub.add_parser("bench", help="measure a stage over held-out objects; writes STAGE.json and STAGE.md")
    p.add_argument("stage", choices=("scan", "robot", "interaction", "segmentation", "completion", "meshing", "full"))
    p.add_argument("--split", choices=("train", "test"), default="test")
    p.add_argument("--per-category", type=int, default=3)
    p.add_argument("--ray", metavar="ADDRESS", help="full: run the objects on a Ray cluster instead of local worker processes")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("data", help="build a network's training data from generated objects (resumable)")
    p.add_argument("kind", choices=("interaction", "segmentation", "completion"),
                   help="completion: the parts' true surfaces; its partial clouds come from the segmentation data")
    p.add_argument("--split", choices=("train", "test"), default="train")
    p.add_argument("--per-category", type=int, help="objects per category (default 40 for interaction, 80 for segmentation and completion)")
    p.add_argument("--masked-states", type=int, default=2, help="interaction: states per object with reconstructed parts masked out")
    p.add_argument("--where2act-pulls", type=int, default=0, help="interaction: per state, pulls executed in Drake for the baseline labels")
    p.add_argument("--near-stop-share", type=float,
                   help="segmentation: share of opened states drawn near the joint's stop, where the loop leaves them (default 0)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", help="default data/KIND")
    p.set_defaults(func=cmd_data)

    p = sub.add_parser("train", help="train a network on its data; weights, loss log and model card go to models/")
    p.add_argument("kind", choices=("interaction", "segmentation", "completion", "meshing"),
                   help="meshing: no data on disk, it draws its clouds from the generated objects' true meshes")
    p.add_argument("--data", help="default data/KIND")
    p.add_argument("--out", help="default models/KIND.pt (segmentation ablations: models/segmentation_VARIANT.pt)")
    p.add_argument("--batch", type=int, help="default 8 (interaction, completion), 4 (segmentation)")
    p.add_argument("--epochs", type=int, help="segmentation and completion (default: their training config's)")
    p.add_argument("--threads", type=int, help="PyTorch threads (default 2, the machine's cores; 1 each to train two networks side by side)")
    p.add_argument("--init", help="weights to go on from (interaction: what their net lacks of the current config starts at zero)")
    p.add_argument("--oversample", nargs="+", metavar="CATEGORY=K",
                   help="interaction and segmentation: draw each state or pair of CATEGORY K times an epoch "
                        "(interaction's default trashcan=4: the lid is the only part facing up; segmentation's none)")
    p.add_argument("--lr", type=float, help="peak learning rate (default 2e-3 for interaction and segmentation, 1e-3 for "
                                            "completion; interaction's phase 2 at half)")
    g = p.add_argument_group("interaction")
    g.add_argument("--epochs-critic", type=int, default=6, help="phase 1: the critic alone")
    g.add_argument("--epochs-joint", type=int, default=8, help="phase 2: all decoders under the critic's guidance")
    g.add_argument("--labels", choices=("rule", "where2act"), default="rule", help="label source (where2act: the baseline)")
    g.add_argument("--map-target", choices=("labels", "critic"), default="labels",
                   help="the interactability map's target with rule labels: the best labelled pull, or the critic's mean (the paper's)")
    g = p.add_argument_group("segmentation")
    g.add_argument("--variant", choices=("full", "wo_motion", "baseline"), default="full",
                   help="the paper's network or one of its two ablations")
    g.add_argument("--start-weight", type=float, help="the start scan's share of the loss (default 0.6; the release's 0.8)")
    g.add_argument("--lovasz-weight", type=float, help="Lovász-softmax (a per-pair mIoU surrogate) beside the cross-entropy (default 0)")
    g = p.add_argument_group("completion")
    g.add_argument("--pairs", default="data/segmentation", help="the scan pairs the partial clouds are cut from")
    g = p.add_argument_group("meshing")
    g.add_argument("--steps", type=int, help="training steps (default 3000)")
    g.add_argument("--per-category", type=int, help="training-split objects per category (default 40)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("calibrate", help="the interaction network's T_a on the robot's own scans of held-out training objects")
    p.add_argument("kind", choices=("interaction",))
    p.add_argument("--model", nargs="+", default=[str(MODELS_DIR / f) for f in ("interaction.pt", "interaction_where2act.pt")],
                   help="weights whose model cards get T_a (default: both label sources, from the same scans)")
    p.add_argument("--per-category", type=int, default=4, help="held-out training objects per category (at most 4)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("demo", help="the main job on the embedded default object")
    p.add_argument("--out", default="runs/demo")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except InputError as e:
        print(f"drake-recon: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
