"""``structpose demo [--out DIR]``: the whole pipeline, end to end, on one machine.

1. ``structpose make-scene``: a synthetic room, 2 training and 2 test sequences.
2. ``structpose convert``: one MCAP bag per sequence (rosbag2 layout).
3. ``structpose train --profile demo --holdout exclude`` on the training sequences (12 + 4
   epochs), which chooses the solver and fits the calibrated confidence on the held-out
   near-path blocks.
4. ``structpose calibrate --write`` of the covariance scale on the first test sequence
   (held out from training; the frames played below are not used for it).
5. The ``relocalize`` node in a process of its own, a recorder node here, and
   ``structpose play`` of the second test sequence's bag into the node over real DDS
   (Fast DDS, loopback only, a ROS domain of its own); what the node publishes is recorded
   into ``DIR/node_run.mcap``.
6. ``structpose replay`` of the same bag offline into ``DIR/replay.mcap``; the node's poses
   must equal the offline ones on every frame the node posed.
7. The error table of the node's poses against the ground truth, the coverage (frames posed
   / frames played), ``structpose evaluate`` for plots, and where everything is.

Each step prints its progress; the commands are printed so that any step can be rerun by
hand. About 19 minutes on 2 CPU cores, 16 of them training (the ``demo`` profile's recipe:
12 + 4 epochs, the same model on any host; ``--stage1-budget-s`` / ``--stage2-budget-s`` cap
the stages in wall-clock seconds instead). Exit status 0 when the
node posed frames and its poses equal the offline ones, 1 otherwise.
"""

from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from structpose_ros.core.publish import DEFAULT_MIN_QUALITY
from structpose_ros.msgs import topics as tp

if TYPE_CHECKING:
    import numpy as np

    from structpose_ros.evaluation.replay import FrameResult

SCENE = "room"
TRAIN_SEQS, TEST_SEQS = 2, 2
NODE = f"/{tp.NODE_NAME}"
POSE_TOPIC = f"{NODE}/{tp.POSE_OUTPUT}"
POSE_COV_TOPIC = f"{NODE}/{tp.POSE_WITH_COVARIANCE_OUTPUT}"
RECORD_TOPICS: dict[str, str | None] = {
    POSE_TOPIC: "geometry_msgs/msg/PoseStamped",
    POSE_COV_TOPIC: "geometry_msgs/msg/PoseWithCovarianceStamped",
    **{f"{NODE}/debug/{k}": "sensor_msgs/msg/Image" for k in tp.DEBUG_OUTPUTS},
    tp.DIAGNOSTICS_TOPIC: "diagnostic_msgs/msg/DiagnosticArray",
}
IMAGE_TOPIC, INFO_TOPIC = tp.IMAGE_TOPIC, tp.CAMERA_INFO_TOPIC
#: Training wall-clock caps (s); 0: none, the profile's epochs decide (demo: 12 + 4, with
#: which the whole demo takes ~19 minutes on 2 cores).
STAGE1_BUDGET_S, STAGE2_BUDGET_S = 0.0, 0.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``structpose demo``."""
    parser.add_argument("--out", type=Path, default=Path("demo_out"),
                        help="folder for everything the demo makes (default ./demo_out)")
    parser.add_argument("--seed", type=int, default=0, help="synthetic scene seed")
    parser.add_argument("--train-frames", type=int, default=200,
                        help="frames per training sequence (default 200)")
    parser.add_argument("--test-frames", type=int, default=100,
                        help="frames per test sequence (default 100)")
    parser.add_argument("--profile", default="demo", help="training profile (default demo)")
    parser.add_argument("--stage1-budget-s", type=float, default=STAGE1_BUDGET_S,
                        help=f"training stage 1 wall-clock budget (default {STAGE1_BUDGET_S:g}"
                             " s; 0: none, the profile's epochs)")
    parser.add_argument("--stage2-budget-s", type=float, default=STAGE2_BUDGET_S,
                        help=f"training stage 2 wall-clock budget (default {STAGE2_BUDGET_S:g}"
                             " s; 0: none, the profile's epochs)")
    parser.add_argument("--rate", type=float, default=1.0,
                        help="playback rate into the node (default 1: the camera's 30 Hz; "
                             "frames the model cannot keep up with are dropped, newest wins)")
    parser.add_argument("--min-quality", type=float, default=DEFAULT_MIN_QUALITY,
                        help=f"the node's min_quality (default {DEFAULT_MIN_QUALITY}); also "
                             "used to pick the frames the covariance is calibrated on")
    parser.add_argument("--reuse", action="store_true",
                        help="keep the scene, bags and model from an earlier run in --out")


def _step(n: int, text: str) -> None:
    print(f"\n=== [{n}/7] {text}", flush=True)


def _run(cmd: list[str], env: dict[str, str] | None = None) -> None:
    print("$ " + " ".join(shlex.quote(c) for c in cmd), flush=True)
    res = subprocess.run(cmd, env=env)
    if res.returncode != 0:
        raise SystemExit(f"structpose demo: step failed (exit {res.returncode}): "
                         f"{' '.join(cmd)}")


def _structpose(*args: str) -> list[str]:
    return [sys.executable, "-m", "structpose_ros.tools.cli", *args]


def _record_node_run(args: argparse.Namespace, model: Path, test_bag: Path, out: Path,
                     env: dict[str, str]) -> tuple[int, Path]:
    """Steps 5: node + recorder + player; returns (frames played, node log)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from structpose_ros.bag.reader import bag_topics
    from structpose_ros.node.relocalize import READY_TEXT
    from structpose_ros.tools.processes import NodeProcess, ros_args
    from structpose_ros.tools.record import Recorder

    for key in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE",
                "FASTRTPS_DEFAULT_PROFILES_FILE"):
        os.environ[key] = env[key]
    log = out / "node.log"
    params = {"model_path": str(model), "device": "cpu", "min_quality": args.min_quality}
    node_cmd = ros_args(params, {"image": IMAGE_TOPIC, "camera_info": INFO_TOPIC})
    print("$ relocalize " + " ".join(shlex.quote(a) for a in node_cmd), flush=True)
    node = NodeProcess.python_module("structpose_ros.node.main", node_cmd, log, env)
    context = rclpy.Context()  # its own: callers may have rclpy initialised already
    rclpy.init(context=context)
    rec_node = rclpy.create_node("structpose_demo_recorder", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(rec_node)
    recorder = Recorder(rec_node, out / "node_run.mcap", RECORD_TOPICS)
    try:
        node.wait_ready(READY_TEXT, 120)
        print(node.output.strip().splitlines()[-1], flush=True)
        recorder.start()
        deadline = time.monotonic() + 30
        while any(rec_node.count_publishers(t) == 0 for t in RECORD_TOPICS):
            executor.spin_once(timeout_sec=0.05)
            if time.monotonic() > deadline:
                raise SystemExit("structpose demo: the recorder did not connect to the node")
        played = next(t.count for t in bag_topics(test_bag) if t.name == IMAGE_TOPIC)
        cmd = _structpose("play", str(test_bag), "--rate", str(args.rate), "--topics",
                          IMAGE_TOPIC, INFO_TOPIC, "--wait-for", IMAGE_TOPIC)
        print("$ " + " ".join(shlex.quote(c) for c in cmd), flush=True)
        player = subprocess.Popen(cmd, env=env)
        while player.poll() is None:
            executor.spin_once(timeout_sec=0.05)
        if player.returncode != 0:
            raise SystemExit(f"structpose demo: play failed (exit {player.returncode})")

        # the last frame is still being processed; wait until the node has gone quiet
        # (diagnostics keep coming every second: watch the frame outputs only)
        def outputs() -> int:
            return sum(n for t, n in recorder.counts.items() if t != tp.DIAGNOSTICS_TOPIC)

        quiet_since, last = time.monotonic(), outputs()
        while time.monotonic() - quiet_since < 3.0:
            executor.spin_once(timeout_sec=0.05)
            if outputs() != last:
                last, quiet_since = outputs(), time.monotonic()
        return played, log
    finally:
        recorder.close()
        executor.remove_node(rec_node)
        rec_node.destroy_node()
        context.try_shutdown()
        code = node.stop()
        print(f"relocalize stopped (exit {code}); log {log}", flush=True)


def _compare(node_bag: Path, replay_bag: Path) -> tuple[int, float, float]:
    """Node poses vs offline replay on the same stamps: (frames compared, max dpos, max drot)."""
    import numpy as np

    from structpose_ros.bag.reader import iter_messages
    from structpose_ros.core.geometry import pose_errors
    from structpose_ros.msgs.poses import pose_matrix
    from structpose_ros.msgs.stamps import stamp_to_ns

    def poses(bag: Path) -> dict[int, np.ndarray]:
        return {stamp_to_ns(m.message.header.stamp): pose_matrix(m.message.pose)
                for m in iter_messages(bag, {POSE_TOPIC})}

    node, offline = poses(node_bag), poses(replay_bag)
    missing = sorted(set(node) - set(offline))
    if missing:
        raise SystemExit(f"structpose demo: the node posed {len(missing)} frames that the "
                         f"offline replay did not (first stamp {missing[0]})")
    if not node:
        return 0, float("nan"), float("nan")
    stamps = sorted(node)
    t_err, r_err = pose_errors(np.stack([node[s] for s in stamps]),
                               np.stack([offline[s] for s in stamps]))
    return len(stamps), float(t_err.max()), float(r_err.max())


def _bag_results(bag: Path, gt: dict[int, np.ndarray]) -> list[FrameResult]:
    """FrameResults of a recorded or replayed run (poses, covariances) for the summary."""
    import numpy as np

    from structpose_ros.bag.reader import iter_messages
    from structpose_ros.core.publish import PublishDecision
    from structpose_ros.core.robot_frames import RobotPose
    from structpose_ros.evaluation.replay import FrameResult
    from structpose_ros.msgs.poses import pose_matrix
    from structpose_ros.msgs.stamps import stamp_to_ns

    poses, covs = {}, {}
    for m in iter_messages(bag, {POSE_TOPIC, POSE_COV_TOPIC}):
        stamp = stamp_to_ns(m.message.header.stamp)
        if m.topic == POSE_TOPIC:
            poses[stamp] = pose_matrix(m.message.pose)
        else:
            covs[stamp] = (pose_matrix(m.message.pose.pose),
                           np.reshape(np.asarray(m.message.pose.covariance), (6, 6)))
    out = []
    for stamp, pose_gt in gt.items():
        rp = None
        if stamp in poses and stamp in covs:
            rp = RobotPose(poses[stamp], covs[stamp][0], covs[stamp][1], float("nan"))
        out.append(FrameResult(stamp, "", PublishDecision(rp, None), gt=pose_gt))
    return out


def _export_debug_png(node_bag: Path, folder: Path, count: int = 3) -> list[Path]:
    """A few recorded debug images as PNG files (upscaled x8, nearest) for viewing."""
    import cv2

    from structpose_ros.bag.reader import iter_messages
    from structpose_ros.msgs.images import image_to_numpy

    folder.mkdir(parents=True, exist_ok=True)
    seen: dict[str, int] = {}
    paths = []
    for m in iter_messages(node_bag, {t for t in RECORD_TOPICS if "/debug/" in t}):
        name = m.topic.rsplit("/", 1)[1]
        k = seen.get(name, 0)
        if k >= count:
            continue
        seen[name] = k + 1
        img = image_to_numpy(m.message)
        big = cv2.resize(img, (img.shape[1] * 8, img.shape[0] * 8),
                         interpolation=cv2.INTER_NEAREST)
        path = folder / f"{name}_{k}.png"
        cv2.imwrite(str(path), big)
        paths.append(path)
    return paths


def run(args: argparse.Namespace) -> int:
    """Run the demo; 0 when every step worked and node and replay agree."""
    from structpose_ros.tools.processes import ros_environment

    start = time.monotonic()
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    scene, bags, run_dir = out / SCENE, out / "bags", out / "train"
    model = run_dir / "model.pt"
    env = ros_environment()
    print(f"structpose demo: everything goes to {out}; ROS domain {env['ROS_DOMAIN_ID']}, "
          "discovery on localhost only", flush=True)

    _step(1, "synthetic scene")
    if not (args.reuse and (scene / "scene.yaml").is_file()):
        _run(_structpose("make-scene", str(scene), "--seed", str(args.seed), "--train-frames",
                         str(args.train_frames), "--test-frames", str(args.test_frames),
                         "--train-sequences", str(TRAIN_SEQS), "--test-sequences",
                         str(TEST_SEQS), "--force"))
    _step(2, "bags")
    seqs = [f"seq-{i:02d}" for i in range(1, TRAIN_SEQS + TEST_SEQS + 1)]
    bag_of = {s: bags / f"{SCENE}_{s}.mcap" for s in seqs}
    if not (args.reuse and all(p.is_file() for p in bag_of.values())):
        _run(_structpose("convert", str(scene), str(bags), "--overwrite"))
    calib_bag, test_bag = bag_of[seqs[TRAIN_SEQS]], bag_of[seqs[TRAIN_SEQS + 1]]
    _step(3, f"training (profile {args.profile})")
    if not (args.reuse and model.is_file()):
        budgets = []
        if args.stage1_budget_s > 0:
            budgets += ["--stage1-time-budget-s", str(args.stage1_budget_s)]
        if args.stage2_budget_s > 0:
            budgets += ["--stage2-time-budget-s", str(args.stage2_budget_s)]
        _run(_structpose("train", str(scene), str(run_dir), "--profile", args.profile,
                         "--split", "train", "--holdout", "exclude", *budgets))
    _step(4, f"covariance calibration on the held-out {calib_bag.name}")
    cmd = _structpose("calibrate", str(model), str(calib_bag), "--write", "--min-quality",
                      str(args.min_quality))
    print("$ " + " ".join(shlex.quote(c) for c in cmd), flush=True)
    if subprocess.run(cmd).returncode != 0:
        print(f"(calibration at min_quality {args.min_quality:g} refused, see above; trying "
              "on all held-out frames)", flush=True)
        if subprocess.run(cmd[:-1] + ["0"]).returncode != 0:
            print("(calibration refused again: the node publishes with the built-in "
                  "covariance scales)", flush=True)

    _step(5, f"relocalize node + structpose play {test_bag.name} over DDS + recorder")
    played, node_log = _record_node_run(args, model, test_bag, out, env)
    node_bag = out / "node_run.mcap"

    _step(6, "offline replay of the same bag, compared with the node")
    from structpose_ros.bag.frames import read_frames
    from structpose_ros.evaluation.replay import summarise
    from structpose_ros.node.config import NodeConfig

    replay_bag = out / "replay.mcap"
    _run(_structpose("replay", str(model), str(test_bag), str(replay_bag), "--min-quality",
                     str(args.min_quality)))
    n, dpos, drot = _compare(node_bag, replay_bag)
    agree = n > 0 and dpos < 1e-6 and drot < 1e-4
    if n == 0:
        print("the node posed no frame (all below min_quality): nothing to compare with the "
              "offline replay", flush=True)
    else:
        print(f"node vs offline replay on the {n} frames the node posed: max position "
              f"difference {dpos:.2e} m, max rotation difference {drot:.2e} deg -> "
              f"{'identical' if agree else 'DIFFERENT'}", flush=True)

    _step(7, "evaluation")
    frames = NodeConfig().frames()
    gt = {f.stamp_ns: f.pose_cam_to_world for f in read_frames(test_bag)
          if f.pose_cam_to_world is not None}
    node_summary = summarise(_bag_results(node_bag, gt), frames)
    offline_summary = summarise(_bag_results(replay_bag, gt), frames)
    _run(_structpose("evaluate", str(model), str(test_bag), "--out", str(out / "eval")))
    pngs = _export_debug_png(node_bag, out / "debug_images")
    print(f"\nnode in the loop, {test_bag.name} played at rate {args.rate:g} "
          f"({played} frames):")
    print(node_summary.table())
    print(f"  coverage (frames posed / frames played)  {node_summary.posed}/{played} = "
          f"{node_summary.posed / max(played, 1):.1%}")
    if node_summary.posed == 0:
        print(f"  (no frame reached min_quality {args.min_quality:g}: the model is too weak; "
              "train longer, e.g. --profile cpu, or pass a lower --min-quality)")
    print("\noffline replay, every frame:")
    print(offline_summary.table())
    print(f"\nplots:         {out / 'eval'}/cumulative_errors.png, examples.png")
    print(f"debug images:  {out / 'debug_images'} ({len(pngs)} PNG), and as topics "
          f"{NODE}/debug/* in {node_bag}")
    print(f"node log:      {node_log}")
    print(f"bags:          {node_bag} (node), {replay_bag} (offline)")
    print(f"took {(time.monotonic() - start) / 60:.1f} min")
    return 0 if agree else 1
