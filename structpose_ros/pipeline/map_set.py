"""Several maps behind one predictor: one model per area, the best one answering each frame.

An area is what one recording maps: a floor, a room, a building. A map set file (YAML; the
node's ``model_path``, replay's and evaluate's CHECKPOINT) lists the maps, each a
checkpoint of ``structpose train``::

    maps:
      - name: floor1
        model: floor1/model.pt        # relative paths are relative to this file's folder
      - name: floor2
        model: floor2/model.pt
        frame_id: map_floor2          # the frame its poses are published in
                                      # (default: the node's map_frame)
        scene_to_map: [0, 0, 3.2, 0, 0, 0, 1]   # its scene frame in frame_id
                                      # [x, y, z, qx, qy, qz, qw] (default: identity)

:meth:`MapSet.predict` runs every candidate map on the frame and answers with the one whose
``quality`` is highest (the calibrated probability that the pose is within tolerance, where
the checkpoint stores a confidence; ties: the first in the file), its pose and scene points
moved into that map's ``frame_id``: a :class:`MapPrediction`, which names the map.
:meth:`MapSet.restrict` (the node's ``map_hint``) limits the candidates (the floor the robot
knows it is on). A map whose checkpoint does
not load is left out with a one-line error naming it (:attr:`MapSet.broken`); the others
work. Every candidate runs the whole network, so latency and memory grow with the number of
candidates (README, "Sites").
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
import yaml

from structpose_ros.core.covariance import CovarianceScale
from structpose_ros.core.robot_frames import transform_from_list
from structpose_ros.model.relocalizer import Prediction, Relocalizer
from structpose_ros.pipeline.config import is_map_set

_KEYS = ("name", "model", "frame_id", "scene_to_map")


class MapSetError(ValueError):
    """A map set that cannot be used; the message names the file, the map and the field."""


@dataclass(frozen=True)
class MapSpec:
    """One map of a map set file: its name, checkpoint, frame and scene -> frame transform."""

    name: str
    model: Path
    frame_id: str
    scene_to_map: np.ndarray = field(default_factory=lambda: np.eye(4))


def _frame_id(where: str, value: Any) -> str:
    if not isinstance(value, str) or not value or value.startswith("/") \
            or any(c.isspace() for c in value):
        raise MapSetError(f"{where}: frame_id must be a non-empty frame id without a leading "
                          f"'/' or spaces (REP 105), got {value!r}")
    return value


def read_map_set(path: str | Path, default_frame: str) -> list[MapSpec]:
    """The maps of a map set file (module docstring); MapSetError naming what is wrong."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as err:
        raise MapSetError(f"map set {path}: cannot be read ({err.strerror or err})") from None
    except yaml.YAMLError as err:
        raise MapSetError(f"map set {path}: not YAML ({str(err).splitlines()[0]})") from None
    maps = data.get("maps") if isinstance(data, dict) else None
    if not isinstance(maps, list) or not maps:
        raise MapSetError(f"map set {path}: needs a non-empty list 'maps', got "
                          f"{type(maps).__name__ if maps is not None else 'none'}")
    specs: list[MapSpec] = []
    for i, entry in enumerate(maps):
        where = f"map set {path}, maps[{i}]"
        if not isinstance(entry, dict):
            raise MapSetError(f"{where}: must be a mapping with name and model, got {entry!r}")
        unknown = sorted(set(entry) - set(_KEYS))
        if unknown:
            raise MapSetError(f"{where}: unknown field {unknown[0]!r} (fields: "
                              f"{', '.join(_KEYS)})")
        name, model = entry.get("name"), entry.get("model")
        if not isinstance(name, str) or not name.strip() or "," in name:
            raise MapSetError(f"{where}: name must be a non-empty text without commas, got "
                              f"{name!r}")
        where = f"map set {path}, map {name!r}"
        if name in (s.name for s in specs):
            raise MapSetError(f"{where}: the name is used twice")
        if not isinstance(model, str) or not model:
            raise MapSetError(f"{where}: model must be a checkpoint path, got {model!r}")
        frame = _frame_id(where, entry.get("frame_id", default_frame))
        try:
            offset = transform_from_list(entry.get("scene_to_map", [0, 0, 0, 0, 0, 0, 1]),
                                         "scene_to_map")
        except (TypeError, ValueError) as err:
            raise MapSetError(f"{where}: {err}") from None
        specs.append(MapSpec(name, path.parent / model, frame, offset))
    return specs


@dataclass
class MapPrediction(Prediction):
    """The chosen map's :class:`Prediction`, its pose and scene points in ``frame_id``.

    ``qualities``: every candidate map's quality, by name; ``covariance_scale``: the chosen
    map's published covariance factors.
    """

    map_name: str = ""
    frame_id: str = ""
    covariance_scale: CovarianceScale | None = None
    qualities: dict[str, float] = field(default_factory=dict)


@dataclass
class LoadedMap:
    """A map of the set with its model and covariance factors."""

    spec: MapSpec
    relocalizer: Relocalizer
    covariance_scale: CovarianceScale | None = None

    @property
    def name(self) -> str:
        """The map's name in the set."""
        return self.spec.name


class MapSet:
    """The maps of a map set file as one predictor (module docstring).

    ``load`` builds a map's Relocalizer from its checkpoint path; an exception it raises
    (CheckpointError, ValueError, OSError) leaves that map out, its one-line error in
    :attr:`broken` and passed to ``log``. MapSetError when no map loads.
    """

    def __init__(self, path: str | Path, default_frame: str,
                 load: Callable[[Path], Relocalizer],
                 log: Callable[[str], None] = print) -> None:
        self.path = Path(path)
        self.maps: list[LoadedMap] = []
        #: Maps left out: name -> the one-line error.
        self.broken: dict[str, str] = {}
        for spec in read_map_set(self.path, default_frame):
            try:
                self.maps.append(LoadedMap(spec, load(spec.model)))
            except (ValueError, OSError) as err:   # CheckpointError is a ValueError
                self.broken[spec.name] = f"map {spec.name!r} ({spec.model}) left out: {err}"
                log(f"map set {self.path}: {self.broken[spec.name]}")
        if not self.maps:
            raise MapSetError(f"map set {self.path}: no map could be loaded ("
                              + "; ".join(self.broken.values()) + ")")
        self.candidates: list[LoadedMap] = list(self.maps)
        for warning in self.mismatches():
            log(f"map set {self.path}: {warning}")

    def mismatches(self) -> list[str]:
        """What makes the maps' answers hard to compare, one line each.

        Another training camera or input size than the first map's (only the first map's
        camera is checked against the live one), or a calibrated confidence in some maps and
        the raw quality figure in others.
        """
        first = self.maps[0]
        out = [f"map {m.name!r} was trained at {m.relocalizer.input_size} with another camera "
               f"than map {first.name!r} ({first.relocalizer.input_size}): the live camera is "
               "checked against the first map's only"
               for m in self.maps[1:]
               if m.relocalizer.input_size != first.relocalizer.input_size
               or not np.allclose(m.relocalizer.camera.K, first.relocalizer.camera.K,
                                  rtol=0.02)]
        calibrated = [m.name for m in self.maps if m.relocalizer.confidence is not None]
        if calibrated and len(calibrated) < len(self.maps):
            out.append(f"maps {', '.join(calibrated)} give a calibrated probability, the others "
                       "the raw quality figure: their qualities are compared as they are")
        return out

    @property
    def names(self) -> list[str]:
        """The loaded maps' names, in file order."""
        return [m.name for m in self.maps]

    @property
    def first(self) -> Relocalizer:
        """The first loaded map's model (its device, precision and camera stand for all)."""
        return self.maps[0].relocalizer

    def map(self, name: str) -> LoadedMap:
        """The loaded map called ``name``; MapSetError naming the maps there are."""
        for m in self.maps:
            if m.name == name:
                return m
        raise MapSetError(f"map {self._unknown(name)}")

    def _unknown(self, name: str) -> str:
        why = " (it did not load)" if name in self.broken else ""
        return f"{name!r} is no map of {self.path}{why}; maps: {', '.join(self.names)}"

    def candidate_names(self, hint: str) -> list[str]:
        """The maps a hint (comma-separated names; "" = all) allows.

        MapSetError for a name the set does not hold, or one that did not load.
        """
        names = [n.strip() for n in hint.split(",") if n.strip()]
        for n in names:
            if n not in self.names:
                raise MapSetError(f"map hint {self._unknown(n)}")
        return names or self.names

    def restrict(self, hint: str) -> None:
        """Only the maps of ``hint`` (see :meth:`candidate_names`) answer from now on."""
        allowed = self.candidate_names(hint)
        self.candidates = [m for m in self.maps if m.name in allowed]

    def set_covariance_scales(self, scale_of: Callable[[Relocalizer], CovarianceScale]
                              ) -> None:
        """Each map's published covariance factors, from its model (and its checkpoint)."""
        for m in self.maps:
            m.covariance_scale = scale_of(m.relocalizer)

    def predict(self, rgb: np.ndarray, K: np.ndarray, *,
                depth: np.ndarray | None = None) -> MapPrediction:
        """The best candidate's prediction, moved into its frame (module docstring)."""
        best: tuple[LoadedMap, Prediction] | None = None
        qualities: dict[str, float] = {}
        for m in self.candidates:
            pred = m.relocalizer.predict(rgb, K, depth=depth)
            q = float(pred.quality) if pred.ok and np.isfinite(pred.quality) else -1.0
            qualities[m.name] = q
            if best is None or q > qualities[best[0].name]:
                best = (m, pred)
        assert best is not None   # the candidates are never empty
        chosen, pred = best
        T = chosen.spec.scene_to_map
        values = {f.name: getattr(pred, f.name) for f in fields(Prediction)}
        values["pose_cam_to_world"] = T @ pred.pose_cam_to_world
        values["scene_coords"] = (pred.scene_coords @ T[:3, :3].T.astype(np.float32)
                                  + T[:3, 3].astype(np.float32))
        return MapPrediction(**values, map_name=chosen.name, frame_id=chosen.spec.frame_id,
                             covariance_scale=chosen.covariance_scale, qualities=qualities)


def open_models(model_path: str | Path, default_frame: str,
                load: Callable[[Path], Relocalizer], log: Callable[[str], None] = print
                ) -> tuple[Relocalizer, MapSet | None]:
    """(the model, None) for a checkpoint, (the first map's model, the set) for a map set."""
    if not is_map_set(model_path):
        return load(Path(model_path)), None
    maps = MapSet(model_path, default_frame, load, log)
    return maps.first, maps


def describe_maps(maps: Iterable[LoadedMap]) -> str:
    """``name (frame_id)`` of each map, comma-separated."""
    return ", ".join(f"{m.name} ({m.spec.frame_id})" for m in maps)


__all__ = ["MapPrediction", "MapSet", "MapSetError", "MapSpec", "describe_maps", "is_map_set",
           "open_models", "read_map_set"]
