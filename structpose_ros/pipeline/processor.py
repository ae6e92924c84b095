"""The work done on one frame, written once: the node, replay and ``bench node`` call it.

A frame is its colour message (``sensor_msgs/Image`` or ``CompressedImage``), the CameraInfo
of its ``frame_id``, an optional depth message registered to it and, for the gate's odom
mode, the odometry pose at its stamp. :class:`FrameProcessor` takes it in two steps:

1. :meth:`~FrameProcessor.admit` - cheap checks of the metadata (no pixel decoded), which the
   node runs in its subscription callback so that a bad frame never displaces a good one in
   the one-slot buffer: the image's encoding, size and step (or a CompressedImage's format),
   a negative stamp, the CameraInfo (:func:`~structpose_ros.msgs.checks.check_camera_info`)
   and the distortion rule (non-zero distortion needs ``rectify`` and a model the
   :class:`~structpose_ros.core.camera.Rectifier` undoes). It also compares the camera with
   the training camera (:attr:`~FrameProcessor.camera_contract`; a warning, not a refusal).
2. :meth:`~FrameProcessor.process` - decode (:mod:`structpose_ros.msgs.frame`), rectify,
   predict, the publish decision (:func:`~structpose_ros.core.publish.decide`) and the
   consistency gate (:class:`~structpose_ros.core.gate.ConsistencyGate`).

With a map set (:class:`~structpose_ros.pipeline.map_set.MapSet` as the predictor) the
chosen map's covariance factors are published, the outcome names the map and its frame, and
the consistency gate starts afresh when the chosen map's frame changes (poses in two frames
are not compared).

Every refusal is a :class:`FrameOutcome` with a :data:`REJECT_REASONS` key, never an
exception, so the node counts it and goes on, and replay counts it and goes on. A depth image
that cannot be used (another ``frame_id``, another field of view, undecodable) is not a
refusal: the frame is posed from its colour image alone and the outcome says so. Each depth
message is used for one frame at most (the node's store and the bag's pairing both take it).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Protocol, cast

import numpy as np

from structpose_ros.core.camera import (
    RECTIFIABLE,
    Rectifier,
    camera_mismatch,
    has_distortion,
)
from structpose_ros.core.gate import ConsistencyGate
from structpose_ros.core.publish import (
    REFUSAL_REASONS,
    PosePrediction,
    PublishDecision,
    decide,
)
from structpose_ros.core.robot_frames import RobotPose
from structpose_ros.model.relocalizer import InputError
from structpose_ros.msgs.checks import (
    INPUT_REASONS,
    FrameRejected,
    check_camera_info,
    check_compressed,
    check_image,
)
from structpose_ros.msgs.frame import DepthRejected, decode_colour, registered_depth
from structpose_ros.msgs.images import is_compressed
from structpose_ros.msgs.stamps import stamp_to_ns
from structpose_ros.msgs.types import CameraInfoLike, CompressedImageLike, ImageLike
from structpose_ros.pipeline.config import ProcessorConfig
from structpose_ros.pipeline.map_set import MapPrediction

#: Reasons a frame is refused -> what they mean (``rejected_<key>`` on /diagnostics): the
#: input checks, the publish decision's ``degenerate``, the consistency gate, and the model
#: refusing the input. A frame below ``min_quality`` is refused as ``low_quality``, counted
#: apart (``frames_low_quality``).
REJECT_REASONS: dict[str, str] = {
    **INPUT_REASONS,
    "degenerate": REFUSAL_REASONS["degenerate"],
    "inconsistent": "the consistency gate refused the pose (parameter gate)",
    "model_error": "the model refused the input",
}

#: What happened to a frame's depth: none given, used, or refused (posed from RGB alone).
DEPTH_USE = ("none", "rgbd", "rejected")


class Predictor(Protocol):
    """What the processor calls (a :class:`~structpose_ros.model.relocalizer.Relocalizer`)."""

    def predict(self, rgb: np.ndarray, K: np.ndarray, *,  # noqa: D102
                depth: np.ndarray | None = None) -> PosePrediction:
        ...


@dataclass(frozen=True)
class Admitted:
    """A frame that passed :meth:`FrameProcessor.admit`, with its calibration."""

    image: ImageLike | CompressedImageLike
    camera_info: CameraInfoLike
    K: np.ndarray
    D: np.ndarray
    distortion_model: str
    stamp_ns: int

    @property
    def frame_id(self) -> str:
        """The colour camera's frame_id."""
        return str(self.image.header.frame_id)


@dataclass
class FrameOutcome:
    """What became of one frame.

    ``decision``: the published poses (``decision.pose``, None when refused) or the reason
    (a :data:`REJECT_REASONS` key, ``""`` when published) with ``detail`` in words;
    ``prediction``: the model's output (None when refused before the model ran);
    ``gated``: the pose the consistency gate refused, if it did; ``depth``: a
    :data:`DEPTH_USE` key, with ``depth_detail`` why a depth image was refused;
    ``times_ms``: milliseconds of ``convert`` (decode, rectify), ``model`` and ``pose``
    (decision and gate); ``map_name`` / ``map_frame``: the map a map set chose and the frame
    its poses are in (``""``: one model, the configured map frame).
    """

    stamp_ns: int
    frame_id: str
    decision: PublishDecision
    prediction: PosePrediction | None = None
    gated: RobotPose | None = None
    depth: str = "none"
    depth_detail: str = ""
    times_ms: dict[str, float] = field(default_factory=dict)
    map_name: str = ""
    map_frame: str = ""

    @property
    def reason(self) -> str:
        """"" for a published frame, else why it was refused."""
        return self.decision.reason

    @property
    def candidate(self) -> RobotPose | None:
        """The pose that passed the publish decision, whether or not the gate passed it."""
        return self.decision.pose if self.decision.pose is not None else self.gated


def check_message(image: ImageLike | CompressedImageLike) -> None:
    """FrameRejected for a colour message whose metadata is unusable (no pixel decoded)."""
    if is_compressed(image):
        check_compressed(image)  # its size is known once decoded
    else:
        check_image(cast(ImageLike, image))
    if image.header.stamp.sec < 0:
        raise FrameRejected("stamp", f"Image.header.stamp.sec {image.header.stamp.sec} is "
                                     "negative")


def _refused(stamp_ns: int, frame_id: str, reason: str, detail: str, **kw: Any
             ) -> FrameOutcome:
    return FrameOutcome(stamp_ns, frame_id, PublishDecision(None, None, reason, detail), **kw)


class FrameProcessor:
    """One frame's messages in, its :class:`FrameOutcome` out (module docstring).

    Holds the state a stream of frames needs: the consistency gate, the rectification maps
    and the last camera-contract verdict. Frames are taken in stamp order.
    """

    def __init__(self, predictor: Predictor, config: ProcessorConfig) -> None:
        self.predictor = predictor
        self.config = config
        self.gate = ConsistencyGate(config.gate)
        self.rectifier = Rectifier()
        #: How the last frame's camera differs from the training camera (None: it does not).
        self.camera_contract: str | None = None
        self._contract_key: tuple[Any, ...] | None = None
        self._gate_frame = ""

    def restart_gate(self) -> None:
        """Forget the poses the consistency gate has seen (the maps that answer changed)."""
        self.gate = ConsistencyGate(self.config.gate)

    def admit(self, image: ImageLike | CompressedImageLike, info: CameraInfoLike
              ) -> Admitted:
        """The frame's calibration, or FrameRejected: step 1 of the module docstring.

        The message itself has passed :func:`check_message` (the node runs it as an image
        arrives, before its CameraInfo may have; :meth:`run` runs both).
        """
        frame_id = str(image.header.frame_id)
        if is_compressed(image):
            width, height = int(info.width), int(info.height)
        else:
            raw = cast(ImageLike, image)
            width, height = int(raw.width), int(raw.height)
        K, D, model = check_camera_info(info, width, height, frame_id)
        if has_distortion(D):
            if not self.config.rectify:
                raise FrameRejected("distortion", f"CameraInfo.d {D.tolist()} is not zero "
                                                  "and parameter rectify is false")
            if model not in RECTIFIABLE:
                raise FrameRejected("distortion", f"distortion model {model!r} cannot be "
                                                  f"rectified ({', '.join(RECTIFIABLE)})")
        if not is_compressed(image):
            self._check_contract(K, width, height)
        return Admitted(image, info, K, D, model, stamp_to_ns(image.header.stamp))

    def process(self, job: Admitted, depth: ImageLike | CompressedImageLike | None = None,
                odom: np.ndarray | None = None) -> FrameOutcome:
        """Step 2 of the module docstring. ``odom``: base in odom at the frame's stamp."""
        cfg = self.config
        t0 = time.perf_counter()
        stamp_ns, frame_id = job.stamp_ns, job.frame_id
        try:
            colour = decode_colour(job.image, job.camera_info)
        except FrameRejected as err:
            return _refused(stamp_ns, frame_id, err.reason, str(err))
        if is_compressed(job.image):
            self._check_contract(colour.K, *colour.size)
        rgb = colour.rgb
        if has_distortion(job.D):
            rgb = self.rectifier.rgb(rgb, job.K, job.D, job.distortion_model)
        depth_m, use, why = None, "none", ""
        if depth is not None:
            try:
                depth_m = registered_depth(depth, frame_id, colour.size)
                use = "rgbd"
            except DepthRejected as err:
                use, why = "rejected", str(err)
        if depth_m is not None and has_distortion(job.D):
            depth_m = self.rectifier.depth(depth_m, job.K, job.D, job.distortion_model)
        t1 = time.perf_counter()
        times = {"convert": (t1 - t0) * 1e3}
        try:
            prediction = self.predictor.predict(rgb, job.K, depth=depth_m)
        except InputError as err:
            return _refused(stamp_ns, frame_id, "model_error", str(err), depth=use,
                            depth_detail=why, times_ms=times)
        t2 = time.perf_counter()
        times["model"] = (t2 - t1) * 1e3
        scale, map_name, map_frame = cfg.covariance_scale, "", ""
        if isinstance(prediction, MapPrediction):
            scale = prediction.covariance_scale or scale
            map_name, map_frame = prediction.map_name, prediction.frame_id
        decision = decide(prediction, cfg.frames, scale, cfg.min_quality)
        gated = None
        if decision.pose is not None:
            if map_frame != self._gate_frame:
                self.restart_gate()
                self._gate_frame = map_frame
            passed, reason = self.gate.check(decision.pose.base_in_map, odom)
            if not passed:
                gated = decision.pose
                decision = PublishDecision(None, decision.raw_covariance, "inconsistent",
                                           reason)
        times["pose"] = (time.perf_counter() - t2) * 1e3
        return FrameOutcome(stamp_ns, frame_id, decision, prediction, gated, use, why, times,
                            map_name, map_frame)

    def run(self, image: ImageLike | CompressedImageLike, info: CameraInfoLike,
            depth: ImageLike | CompressedImageLike | None = None,
            odom: np.ndarray | None = None) -> FrameOutcome:
        """:meth:`admit` then :meth:`process`; a refusal of either is the outcome."""
        try:
            check_message(image)
            job = self.admit(image, info)
        except FrameRejected as err:
            return _refused(stamp_to_ns(image.header.stamp), str(image.header.frame_id),
                            err.reason, str(err))
        return self.process(job, depth, odom)

    def _check_contract(self, K: np.ndarray, width: int, height: int) -> None:
        camera = self.config.camera
        if camera is None:
            return
        key = (tuple(K.ravel()), width, height)
        if key != self._contract_key:
            self._contract_key = key
            self.camera_contract = camera_mismatch(K, width, height, camera,
                                                   self.config.intrinsics_tolerance)


__all__ = ["DEPTH_USE", "REJECT_REASONS", "Admitted", "FrameOutcome", "FrameProcessor",
           "Predictor", "ProcessorConfig", "check_message"]
