"""Live video: depth on frames as they arrive, with a latency budget and bounded memory.

:class:`Stream` takes any iterable of frames (a list, a generator, :class:`cmde.files.frames.Capture` of a
camera, a file or a URL) and yields ``(depth, confidence, info)`` per frame, in order
(:meth:`cmde.models.Predictor.stream` makes one for a model):

1. **Arrival.** A reader thread takes the frames from the source as it gives them and stamps
   each with its arrival time; a frame's latency runs from that stamp to the moment its depth is
   yielded. Frames wait in a buffer of at most ``buffer``. Without a budget the reader waits
   while the buffer is full, so that every frame is processed (a file); with a budget it never
   waits, and a full buffer drops its oldest frame.
2. **Budget.** When the model is free, the oldest waiting frame is dropped while a newer one
   waits too and it would exceed ``latency_budget_ms``: its age plus the time a frame takes (the
   median of the last 16) is more. The newest frame is never dropped for lateness: with a budget
   below the model's own time the stream shows the latest frame at the model's pace, not nothing.
   Dropped frames are counted (:attr:`FrameInfo.dropped`, :meth:`Stream.summary`) and logged,
   one line per run of them and its reason (logger ``cmde.video.stream``). A source read faster
   than the model (a file, a list: they arrive at once) fills the buffer: with a budget its
   frames are dropped as they come, so give a budget to live sources only, or pace a file at its
   frame rate (``cmde-predict`` does).
3. **Overlap.** With a stabiliser, the optical flow from the last frame followed runs in a second
   thread while the model computes the depth (the flow needs only the images); the fusion then
   follows (:class:`~cmde.video.stabiliser.Stabiliser`). Frames are processed one at a time: a
   batch would wait for its last frame.
4. **Memory.** The buffer, the stabiliser's state and fixed-size latency histograms: never the
   video, however long the stream runs.

The frames' timings (:class:`FrameInfo`) split the latency into the wait in the buffer, the
model's forward pass and the stabiliser's added time (what it adds after the model finishes).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from cmde.video.flow import Flow
from cmde.video.stabiliser import Stabiliser

log = logging.getLogger(__name__)

FramePredict = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray | None]]  # RGB → (depth, confidence)
RECENT = 16  # frames whose median processing time predicts the next one's


def paced(frames: Iterable[np.ndarray], fps: float) -> Iterator[np.ndarray]:
    """``frames``, each at its time ``1 / fps`` after the one before it, as a camera gives them
    (a file or a list replayed as if live)."""
    start = time.perf_counter()
    for i, rgb in enumerate(frames):
        time.sleep(max(0.0, start + i / fps - time.perf_counter()))
        yield rgb


@dataclass(frozen=True)
class FrameInfo:
    """One frame of a :class:`Stream`: where it came from and how long it took (ms).

    Attributes:
        index: Its place in the source, from 0, dropped frames counted.
        rgb: The frame, H×W×3 uint8 RGB.
        latency_ms: From its arrival to its depth: ``waited_ms + model_ms + stabiliser_ms``.
        waited_ms: Its time in the buffer, waiting for the model.
        model_ms: The model's forward pass.
        stabiliser_ms: What the stabiliser added after the model (0 without one).
        dropped: The frames dropped before it was taken.
        flow: The optical flow from the last frame followed (None: no stabiliser, or a first
            frame; a lost frame's is the flow that failed to follow it).
    """

    index: int
    rgb: np.ndarray
    latency_ms: float
    waited_ms: float
    model_ms: float
    stabiliser_ms: float
    dropped: int
    flow: Flow | None


class Histogram:
    """Durations in ms, counted in 0.1 ms bins up to ``limit_ms`` (longer ones in the last bin):
    quantiles of any number of frames in fixed memory.

    Examples:
        >>> h = Histogram()
        >>> for ms in (10.0, 20.0, 30.0, 40.0):
        ...     h.add(ms)
        >>> h.count, h.quantile(0.5), h.mean
        (4, 20.0, 25.0)
    """

    BIN_MS = 0.1

    def __init__(self, limit_ms: float = 10_000.0):
        self.counts = np.zeros(int(limit_ms / self.BIN_MS) + 1, np.int64)
        self.count, self.total = 0, 0.0

    def add(self, ms: float) -> None:
        self.counts[min(int(round(ms / self.BIN_MS)), len(self.counts) - 1)] += 1
        self.count += 1
        self.total += ms

    @property
    def mean(self) -> float | None:
        return self.total / self.count if self.count else None

    def quantile(self, q: float) -> float | None:
        """The smallest bin value with at least a share ``q`` of the durations at or below it."""
        if not self.count:
            return None
        rank = max(1, int(np.ceil(q * self.count)))
        return round(float(np.searchsorted(np.cumsum(self.counts), rank)) * self.BIN_MS, 1)

    def summary(self) -> dict[str, float | None]:
        return {"median": self.quantile(0.5), "p95": self.quantile(0.95), "mean": self.mean}


class Stream:
    """Depth over a live source (module docstring); iterate it once.

    Args:
        frames: Any iterable of H×W×3 uint8 RGB frames, read in a thread of its own.
        predict: The model: a frame → (depth H×W, confidence H×W or None), NumPy.
        stabiliser: The online fusion applied to each frame, or None.
        latency_budget_ms: Frames that would be later than this are dropped while newer ones wait
            (step 2); None: none is dropped.
        buffer: The most frames waiting at once.

    Raises:
        ValueError: ``latency_budget_ms`` or ``buffer`` not positive.
    """

    def __init__(
        self,
        frames: Iterable[np.ndarray],
        predict: FramePredict,
        stabiliser: Stabiliser | None = None,
        latency_budget_ms: float | None = None,
        buffer: int = 8,
    ):
        if latency_budget_ms is not None and not latency_budget_ms > 0:
            raise ValueError(f"latency_budget_ms={latency_budget_ms}: expected a positive number of ms, or None")
        if buffer < 1:
            raise ValueError(f"buffer={buffer}: expected at least 1 frame")
        self.frames, self.predict, self.stabiliser = frames, predict, stabiliser
        self.budget, self.buffer = latency_budget_ms, buffer
        self.latency, self.model, self.added = Histogram(), Histogram(), Histogram()
        self.dropped = self.processed = 0
        self._waiting: deque[tuple[int, float, np.ndarray]] = deque()
        self._recent: deque[float] = deque(maxlen=RECENT)
        self._runs = {"late": Run(), "overflow": Run()}  # dropped frames not yet logged, by why
        # reentrant (the default): close() may run in a signal handler while this thread holds it
        self._cond = threading.Condition(threading.RLock())
        self._stopping = self._done = False  # plain flags, read and written under _cond only
        self._error: BaseException | None = None

    def __iter__(self) -> Iterator[tuple[np.ndarray, np.ndarray | None, FrameInfo]]:
        reader = threading.Thread(target=self._read, name="cmde-stream-reader", daemon=True)
        reader.start()
        try:
            with ThreadPoolExecutor(1, thread_name_prefix="cmde-stream-flow") as flows:
                while (item := self._take()) is not None:
                    yield self._process(*item, flows)
            with self._cond:
                error, self._error = self._error, None
            if error is not None:
                raise error
        finally:
            self.close()
            reader.join(timeout=1)  # a source stuck in a read is left to its daemon thread
            self._log_runs()

    def close(self) -> None:
        """Stop reading the source (the iteration ends after the frame in hand). Safe to call
        from a signal handler: it takes only the stream's reentrant lock."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()

    def summary(self) -> dict:
        """The frames processed and dropped, and each timing's median, p95 and mean (ms)."""
        return {
            "frames": self.processed,
            "dropped": self.dropped,
            "latency_budget_ms": self.budget,
            "latency_ms": self.latency.summary(),
            "model_ms": self.model.summary(),
            "stabiliser_ms": self.added.summary(),
        }

    def _read(self) -> None:
        try:
            for index, frame in enumerate(self.frames):
                with self._cond:
                    while self.budget is None and len(self._waiting) >= self.buffer and not self._stopping:
                        self._cond.wait()
                    if self._stopping:
                        return
                    if len(self._waiting) >= self.buffer:  # with a budget: the oldest gives way
                        self._drop(self._waiting.popleft(), "overflow")
                    self._waiting.append((index, time.perf_counter(), frame))
                    self._cond.notify_all()
        except BaseException as error:  # re-raised in the consumer, after the frames before it
            with self._cond:
                self._error = error
        finally:
            with self._cond:
                self._done = True
                self._cond.notify_all()

    def _take(self) -> tuple[int, float, np.ndarray, int] | None:
        """The next frame to process (index, arrival, frame, the frames dropped before it), or None."""
        with self._cond:
            while not self._waiting and not self._done and not self._stopping:
                self._cond.wait()
            if not self._waiting or self._stopping:
                return None
            if self.budget is not None:
                expected = float(np.median(self._recent)) if self._recent else 0.0
                now = time.perf_counter()
                while len(self._waiting) > 1 and (now - self._waiting[0][1]) * 1e3 + expected > self.budget:
                    self._drop(self._waiting.popleft(), "late")
            index, arrived, frame = self._waiting.popleft()
            dropped = self.dropped
            self._cond.notify_all()
        self._log_runs()
        return index, arrived, frame, dropped

    def _drop(self, item: tuple[int, float, np.ndarray], why: str) -> None:
        self.dropped += 1
        self._runs[why].add(item[0])

    def _log_runs(self) -> None:
        with self._cond:
            runs, self._runs = self._runs, {"late": Run(), "overflow": Run()}
        for why, run in runs.items():
            if run.count:
                reason = (
                    f"later than the {self.budget:g} ms budget"
                    if why == "late"
                    else f"the buffer of {self.buffer} was full (the source outruns the model)"
                )
                log.info("dropped %d frame(s), %d–%d: %s", run.count, run.first, run.last, reason)

    def _process(
        self, index: int, arrived: float, rgb: np.ndarray, dropped: int, flows: ThreadPoolExecutor
    ) -> tuple[np.ndarray, np.ndarray | None, FrameInfo]:
        start = time.perf_counter()
        flow = flows.submit(self.stabiliser.flow_for, rgb) if self.stabiliser is not None else None
        depth, confidence = self.predict(rgb)
        modelled = time.perf_counter()
        if self.stabiliser is not None:
            depth, confidence, flow = self.stabiliser(rgb, depth, confidence, flow.result())
        end = time.perf_counter()
        info = FrameInfo(
            index=index,
            rgb=rgb,
            latency_ms=(end - arrived) * 1e3,
            waited_ms=(start - arrived) * 1e3,
            model_ms=(modelled - start) * 1e3,
            stabiliser_ms=(end - modelled) * 1e3,
            dropped=dropped,
            flow=flow,
        )
        self._recent.append((end - start) * 1e3)
        self.latency.add(info.latency_ms)
        self.model.add(info.model_ms)
        self.added.add(info.stabiliser_ms)
        self.processed += 1
        return depth, confidence, info


@dataclass
class Run:
    """A run of dropped frames, logged as one line: how many, the first and the last index."""

    count: int = 0
    first: int = -1
    last: int = -1

    def add(self, index: int) -> None:
        self.first = index if self.count == 0 else self.first
        self.last, self.count = index, self.count + 1
