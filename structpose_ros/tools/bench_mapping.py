"""``structpose bench mapping [SCENE]``: error against training minutes (a learning curve).

The benchmark itself is :mod:`structpose_ros.bench.mapping`.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``structpose bench mapping``."""
    parser.add_argument("scene", type=Path, nargs="?", default=None, metavar="SCENE",
                        help="7-Scenes-layout scene folder (default: the synthetic room with "
                             "800 mapping frames, rendered into --out)")
    parser.add_argument("--budgets", default="5,10,20,50", metavar="MINUTES",
                        help="training budgets in minutes, increasing (default %(default)s)")
    parser.add_argument("--train-config", type=Path, action="append", default=[],
                        metavar="YAML",
                        help="TrainConfig fields applied over the cpu profile (a lever; "
                             "repeat for several, each trained at every budget); the "
                             "unmodified profile then trains once as the reference")
    parser.add_argument("--reference-min", type=float, default=None, metavar="MINUTES",
                        help="the reference run's budget with --train-config (default: the "
                             "largest budget)")
    parser.add_argument("--reference-profile", action="store_true",
                        help="the reference trains the unmodified cpu profile for its own "
                             "epochs (30 + 10), whatever they take here, instead of minutes")
    parser.add_argument("--lever-epochs", action="store_true",
                        help="each --train-config trains once for the epochs it gives (a "
                             "candidate profile; --budgets unused), judged on the minutes it "
                             "takes here")
    parser.add_argument("--far-split", default="", choices=("test", "validation"),
                        help="SCENE's split of far views (default: validation where SCENE "
                             "has a ValidationSplit.txt, else test)")
    parser.add_argument("--out", type=Path, default=Path("runs/bench-mapping"),
                        help="working folder (scene, runs, curve; default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="scene and training seed")
    parser.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto")
    parser.add_argument("--step-times", action="store_true",
                        help="only time geometry steps of the cpu profile under the levers "
                             "that change a step's cost (channels-last, torch.compile, frozen "
                             "trunk layers, crops), interleaved against the baseline; minutes")
    parser.add_argument("--quick", action="store_true",
                        help="smoke run: tiny scene, budgets of seconds (numbers mean nothing)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    """Run the benchmark."""
    import sys

    from structpose_ros.bench import mapping

    if args.step_times:
        from structpose_ros.bench import step_times

        return step_times.run()
    try:
        budgets = mapping.parse_budgets(args.budgets)
    except ValueError as err:
        print(f"structpose bench mapping: {err}", file=sys.stderr)
        return 2
    if args.reference_min is not None and args.reference_min <= 0:
        print(f"structpose bench mapping: --reference-min must be positive, got "
              f"{args.reference_min}", file=sys.stderr)
        return 2
    if args.reference_min is not None and args.reference_profile:
        print("structpose bench mapping: --reference-min and --reference-profile both name "
              "the reference; give one", file=sys.stderr)
        return 2
    if args.lever_epochs and not args.train_config:
        print("structpose bench mapping: --lever-epochs trains the --train-config files; give "
              "one or more", file=sys.stderr)
        return 2
    names = [p.stem for p in args.train_config]
    if len(set(names)) < len(names) or "cpu" in names:
        print(f"structpose bench mapping: --train-config files need distinct names other than "
              f"'cpu' (their stems label the runs), got {names}", file=sys.stderr)
        return 2
    return mapping.run(mapping.MappingOptions(
        args.scene, budgets, args.reference_min, args.reference_profile, args.out,
        args.far_split, tuple(args.train_config), args.lever_epochs, args.seed, args.device,
        args.quick, not args.no_progress))
