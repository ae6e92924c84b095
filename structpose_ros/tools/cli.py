"""The ``structpose`` command line: one executable, one subcommand per job.

Each subcommand lives in its own module of :mod:`structpose_ros.tools` exposing
``add_arguments(parser)`` and ``run(args) -> int``; modules are imported only when their
subcommand runs, so ``structpose --help`` stays fast (no torch import), and the process
environment is prepared before any of them loads torch.

Errors: a subcommand reports the errors of its input itself, in one line. What still
reaches :func:`main` is sorted by :func:`expected_error`: an error of the input or of the
file system (a missing file, an unwritable output folder, a damaged bag) is one line naming
the file, field or value, exit status 1; anything else is a bug, "an unexpected error".
"""

from __future__ import annotations

import argparse
import errno
import importlib
import os
import sys

from structpose_ros.core.environment import prepare_process

#: Set to show the traceback of an unexpected error instead of its one-line summary.
DEBUG_VARIABLE = "STRUCTPOSE_DEBUG"
#: name -> (module, one-line help). Nested commands ("bench latency") use a space.
COMMANDS: dict[str, tuple[str, str]] = {
    "make-scene": ("structpose_ros.tools.make_scene",
                   "write a synthetic scene in the 7-Scenes layout"),
    "convert": ("structpose_ros.tools.convert",
                "convert a 7-Scenes-layout scene into one MCAP bag per sequence"),
    "bench latency": ("structpose_ros.tools.bench_latency",
                      "per-stage inference latency, eager vs optimised"),
    "play": ("structpose_ros.tools.play", "publish a bag's topics over ROS with recorded timing"),
    "record": ("structpose_ros.tools.record", "record ROS topics into an MCAP bag"),
    "replay": ("structpose_ros.tools.replay",
               "run a checkpoint over a bag offline; write poses, debug images, ground truth"),
    "calibrate": ("structpose_ros.tools.calibrate",
                  "fit the published covariance's scale on held-out bags"),
    "quantize": ("structpose_ros.tools.quantize",
                 "calibrate a checkpoint's int8 network and check it against float32"),
    "demo": ("structpose_ros.tools.demo",
             "synthetic scene -> bags -> training -> node over DDS -> error table"),
    "bench node": ("structpose_ros.tools.bench_node",
                   "end-to-end latency, drops and memory of the relocalize node"),
    "train": ("structpose_ros.tools.train",
              "train a model on a scene folder or bag (geometry, then pose stage)"),
    "evaluate": ("structpose_ros.tools.evaluate",
                 "pose / depth accuracy and failure awareness of a checkpoint"),
    "bench accuracy": ("structpose_ros.tools.bench_accuracy",
                       "structpose vs PoseNet, PnP-RANSAC, ablations on a synthetic scene"),
    "bench mapping": ("structpose_ros.tools.bench_mapping",
                      "how long to map: error against training minutes, with the curve"),
    "bench offpath": ("structpose_ros.tools.bench_offpath",
                      "a model off its mapped path: accuracy, confidence, covariance"),
    "bench gpu": ("structpose_ros.tools.bench_gpu",
                  "inference and training speed per precision on one GPU (torch, numpy, "
                  "OpenCV only)"),
}


#: The package whose own exception classes are expected errors (raised for unusable input).
_PACKAGE = "structpose_ros"


def expected_error(err: BaseException) -> str | None:
    """The one-line message of an expected error; None for a bug (an unexpected error).

    Expected: the project's own errors (BagError, CheckpointError, SourceError, ConfigError,
    ...: raised for input that cannot be used, their text names the file, field or value)
    and the file system's (OSError: a missing file, a folder that cannot be written, a full
    disk), named with the file(s) they are about.
    """
    if isinstance(err, OSError):
        names = [os.fsdecode(n) for n in (err.filename, err.filename2) if n is not None]
        reason = err.strerror or str(err) or type(err).__name__
        if err.errno == errno.ENOTDIR:
            reason += " (a part of the path is a file, not a folder)"
        return f"{' -> '.join(names)}: {reason}" if names else reason
    if any(c.__module__.split(".")[0] == _PACKAGE for c in type(err).__mro__):
        return str(err) or type(err).__name__
    return None


def _parser() -> argparse.ArgumentParser:
    lines = [f"  {name:<18} {text}" for name, (_, text) in COMMANDS.items()]
    parser = argparse.ArgumentParser(
        prog="structpose",
        description="structpose_ros tools: scenes, bags, training, evaluation, benchmarks.",
        epilog=("commands:\n" + "\n".join(lines)
                + "\n\nrun 'structpose COMMAND --help' for its options"),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("command", nargs="?", help="one of the commands below")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``structpose`` executable (prepares the process before any torch)."""
    prepare_process()
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _parser()
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        return 0
    name = argv[0]
    if len(argv) > 1 and f"{argv[0]} {argv[1]}" in COMMANDS:
        name = f"{argv[0]} {argv[1]}"
    if name not in COMMANDS:
        subs = [c for c in COMMANDS if c.startswith(name + " ")]
        if subs and len(argv) > 1 and argv[1] in ("-h", "--help"):
            print(f"usage: structpose {name} {{{','.join(c.split(' ', 1)[1] for c in subs)}}}"
                  " ...\n")
            for c in subs:
                print(f"  {c.split(' ', 1)[1]:10s} {COMMANDS[c][1]}")
            print(f"\nrun 'structpose {name} COMMAND --help' for its options")
            return 0
        if subs:
            parser.exit(2, f"structpose {name}: needs one of: "
                           f"{', '.join(c.split(' ', 1)[1] for c in subs)}\n")
        parser.exit(2, f"structpose: unknown command {name!r}; see 'structpose --help'\n")
    module_name, text = COMMANDS[name]
    rest = argv[len(name.split(" ")):]
    module = importlib.import_module(module_name)
    sub = argparse.ArgumentParser(prog=f"structpose {name}", description=text)
    module.add_arguments(sub)
    args = sub.parse_args(rest)
    args.command_argv = rest   # for commands that start themselves again (train --nproc)
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except Exception as err:  # noqa: BLE001 - the last line of defence: one line, no traceback
        if os.environ.get(DEBUG_VARIABLE):
            raise
        expected = expected_error(err)
        if expected is not None:
            print(f"structpose {name}: {expected}", file=sys.stderr)
            return 1
        print(f"structpose {name}: {type(err).__name__}: {err} (an unexpected error; set "
              f"{DEBUG_VARIABLE}=1 for the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
