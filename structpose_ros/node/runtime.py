"""The node's rclpy-free machinery: newest-frame buffer, counters and per-reason throttling.

Times are ``time.monotonic()`` seconds unless a name says otherwise.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, OrderedDict, deque
from collections.abc import Hashable, Iterable
from dataclasses import asdict, dataclass
from typing import Any, Generic, TypeVar

import numpy as np

from structpose_ros.node.health import HealthInput

T = TypeVar("T")
KeyT = TypeVar("KeyT", bound=Hashable)


class BoundedCache(Generic[KeyT, T]):
    """A least-recently-used map of at most ``size`` entries (e.g. CameraInfo per frame_id)."""

    def __init__(self, size: int) -> None:
        self.size = size
        self.evicted = 0
        self._items: OrderedDict[KeyT, T] = OrderedDict()

    def put(self, key: KeyT, value: T) -> None:
        """Store ``value`` under ``key``, evicting the least recently used beyond ``size``."""
        self._items[key] = value
        self._items.move_to_end(key)
        while len(self._items) > self.size:
            self._items.popitem(last=False)
            self.evicted += 1

    def get(self, key: KeyT) -> T | None:
        """The value under ``key`` (now the most recently used), or None."""
        if key not in self._items:
            return None
        self._items.move_to_end(key)
        return self._items[key]

    def __len__(self) -> int:
        return len(self._items)


class StampedStore(Generic[T]):
    """The last ``size`` stamped messages of a topic (depth, odometry), found by stamp.

    Thread-safe: the subscription callback adds, the worker looks up (and may wait).
    """

    def __init__(self, size: int = 30) -> None:
        self._cond = threading.Condition()
        self._items: deque[tuple[int, T]] = deque(maxlen=size)

    def add(self, stamp_ns: int, item: T) -> None:
        """Store a message with its header stamp."""
        with self._cond:
            self._items.append((stamp_ns, item))
            self._cond.notify_all()

    def nearest(self, stamp_ns: int, tolerance_ns: int, wait_s: float = 0.0,
                take: bool = False) -> tuple[int, T] | None:
        """(stamp, message) nearest ``stamp_ns`` within ``tolerance_ns``, or None.

        Waits up to ``wait_s`` for one to arrive when none is there yet (a depth image
        often arrives just after its colour image). ``take``: the message found is removed,
        so it serves one frame only (depth, as a bag's frames pair it).
        """
        deadline = time.monotonic() + wait_s
        with self._cond:
            while True:
                best = min(self._items, key=lambda it: abs(it[0] - stamp_ns), default=None)
                if best is not None and abs(best[0] - stamp_ns) <= tolerance_ns:
                    if take:
                        self._items.remove(best)
                    return best
                newest = self._items[-1][0] if self._items else None
                left = deadline - time.monotonic()
                if left <= 0 or (newest is not None and newest > stamp_ns + tolerance_ns):
                    return None
                self._cond.wait(left)


class NewestFrameBuffer(Generic[T]):
    """A one-slot hand-over from the subscription callback to the worker thread.

    :meth:`put` never blocks: a frame still waiting is replaced (the newer frame wins) and
    counted as dropped. :meth:`take` blocks until a frame is there or the buffer is closed.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: T | None = None
        self._closed = False

    def put(self, item: T) -> bool:
        """Offer ``item``; True when it replaced an unprocessed one (a drop)."""
        with self._cond:
            replaced = self._item is not None
            self._item = item
            self._cond.notify()
            return replaced

    def take(self, timeout: float | None = None) -> T | None:
        """The waiting frame (removing it), or None after ``timeout`` s or once closed."""
        with self._cond:
            if self._item is None and not self._closed:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            return item

    def close(self) -> None:
        """Wake the worker; later :meth:`take` calls return at once."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._closed


class ReasonThrottle:
    """Lets a message of a given key through at most once per ``period`` seconds."""

    def __init__(self, period: float) -> None:
        self.period = period
        self._last: dict[str, float] = {}
        self._lock = threading.Lock()

    def allow(self, key: str, now: float | None = None) -> bool:
        """Whether a message for ``key`` may be logged now (and, if so, note the time)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self.period:
                return False
            self._last[key] = now
            return True


@dataclass
class WindowSummary:
    """Count, mean, percentiles and max of a window of values (NaN when empty)."""

    n: int
    mean: float
    p50: float
    p90: float
    p95: float
    p99: float
    max: float

    @classmethod
    def of(cls, values: Iterable[float]) -> WindowSummary:
        """Summary of a sequence of numbers."""
        v = np.asarray(list(values), dtype=np.float64)
        if v.size == 0:
            return cls(0, *([float("nan")] * 6))
        p50, p90, p95, p99 = (float(x) for x in np.percentile(v, [50, 90, 95, 99]))
        return cls(int(v.size), float(v.mean()), p50, p90, p95, p99, float(v.max()))

    def as_dict(self) -> dict[str, float]:
        """The fields as a plain dict (for JSON)."""
        return asdict(self)


class NodeStats:
    """Thread-safe counters and latency windows of the relocalize node.

    ``received``: Image messages that arrived; ``rejected[reason]``: refused frames;
    ``dropped``: valid frames replaced before the worker took them; ``processed``: frames
    the model ran on; ``published``: poses published; ``low_quality``: processed frames
    below ``min_quality``. Latencies in milliseconds: ``processing`` from an image's arrival
    to its pose being published, ``model`` the :meth:`Relocalizer.predict` call alone, and
    per-stage times of the node's own work (:meth:`add_stage_time`).
    """

    def __init__(self, window: int = 200, rate_window_s: float = 5.0) -> None:
        self._lock = threading.Lock()
        self.received = 0
        self.processed = 0
        self.published = 0
        self.low_quality = 0
        self.dropped = 0
        self.rejected: Counter[str] = Counter()
        self.processing_ms: deque[float] = deque(maxlen=window)
        self.model_ms: deque[float] = deque(maxlen=window)
        self._window = window
        self.stage_ms: dict[str, deque[float]] = {}
        self._arrivals: deque[float] = deque()
        self._rate_window = rate_window_s
        self.last_quality = float("nan")
        self.started = time.monotonic()
        self.last_frame: float | None = None
        self.last_publish: float | None = None
        self.refused_since_publish: Counter[str] = Counter()
        self.qualities_since_publish: deque[float] = deque(maxlen=window)
        self.model_failed = ""
        self.counts: Counter[str] = Counter()  # other events, reported under their own name

    def count_received(self, now: float | None = None) -> None:
        """One Image message arrived."""
        now = time.monotonic() if now is None else now
        with self._lock:
            self.received += 1
            self.last_frame = now
            self._arrivals.append(now)
            while self._arrivals and now - self._arrivals[0] > self._rate_window:
                self._arrivals.popleft()

    def count_rejected(self, reason: str) -> None:
        """One frame refused for ``reason``."""
        with self._lock:
            self.rejected[reason] += 1
            self.refused_since_publish[reason] += 1

    def count_dropped(self) -> None:
        """One valid frame replaced by a newer one before processing."""
        with self._lock:
            self.dropped += 1

    def count_processed(self, model_ms: float, quality: float) -> None:
        """The model ran on a frame."""
        with self._lock:
            self.processed += 1
            self.model_ms.append(model_ms)
            self.last_quality = quality
            self.qualities_since_publish.append(quality)
            self.model_failed = ""

    def count_published(self, processing_ms: float) -> None:
        """A pose was published ``processing_ms`` after its image arrived."""
        with self._lock:
            self.published += 1
            self.processing_ms.append(processing_ms)
            self.last_publish = time.monotonic()
            self.refused_since_publish.clear()
            self.qualities_since_publish.clear()

    def count(self, event: str) -> None:
        """One more ``event`` (reported as its own key, e.g. ``frames_rgbd``)."""
        with self._lock:
            self.counts[event] += 1

    def model_error(self, message: str) -> None:
        """The model failed on a frame (ERROR on /diagnostics until it runs again)."""
        with self._lock:
            self.rejected["model_error"] += 1
            self.refused_since_publish["model_error"] += 1
            self.model_failed = message

    def add_stage_time(self, stage: str, ms: float) -> None:
        """Time (ms) one frame spent in a named stage (reported as ``stage_<name>_ms``)."""
        with self._lock:
            self.stage_ms.setdefault(stage, deque(maxlen=self._window)).append(ms)

    def count_low_quality(self) -> None:
        """A processed frame scored below min_quality."""
        with self._lock:
            self.low_quality += 1
            self.refused_since_publish["low_quality"] += 1

    def input_rate_hz(self, now: float | None = None) -> float:
        """Image arrivals per second over the last ``rate_window_s`` seconds."""
        now = time.monotonic() if now is None else now
        with self._lock:
            recent = [t for t in self._arrivals if now - t <= self._rate_window]
        if len(recent) < 2:
            return 0.0
        return (len(recent) - 1) / max(recent[-1] - recent[0], 1e-9)

    def key_values(self, reasons: Any) -> dict[str, str]:
        """Everything as strings for a DiagnosticStatus, ``rejected_<reason>`` for each reason."""
        rate = self.input_rate_hz()
        with self._lock:
            proc = WindowSummary.of(self.processing_ms)
            model = WindowSummary.of(self.model_ms)
            out = {
                "input_rate_hz": f"{rate:.2f}",
                "frames_received": str(self.received),
                "frames_processed": str(self.processed),
                "poses_published": str(self.published),
                "frames_dropped": str(self.dropped),
                "frames_low_quality": str(self.low_quality),
                "frames_rejected": str(sum(self.rejected.values())),
                "last_quality": f"{self.last_quality:.4f}",
                "processing_latency_ms_mean": f"{proc.mean:.2f}",
                "processing_latency_ms_p95": f"{proc.p95:.2f}",
                "processing_latency_ms_max": f"{proc.max:.2f}",
                "model_latency_ms_mean": f"{model.mean:.2f}",
            }
            for stage, values in self.stage_ms.items():
                out[f"stage_{stage}_ms_mean"] = f"{WindowSummary.of(values).mean:.2f}"
            for reason in reasons:
                out[f"rejected_{reason}"] = str(self.rejected[reason])
            out.update({k: str(v) for k, v in sorted(self.counts.items())})
        return out

    def health_input(self, now: float, rejected_since_report: int, camera_mismatch: str
                     ) -> HealthInput:
        """A consistent snapshot for :func:`structpose_ros.node.health.health`."""
        with self._lock:
            return HealthInput(now, self.started, self.last_frame, self.last_publish,
                               Counter(self.refused_since_publish),
                               tuple(self.qualities_since_publish), rejected_since_report,
                               self.model_failed, camera_mismatch)
