"""Dynamic batching: requests that arrive together share one defended forward pass.

One worker thread owns the predictor (a fail-closed wrapper from :mod:`bera.defense.fail_closed`,
which is not thread-safe: ``last_info`` belongs to the last call). It waits for a first request,
then gathers more until ``max_batch`` frames are queued or ``max_wait_ms`` has passed since the
first one, and runs them as one ``predict`` call. Each caller gets its own row back: its action,
its row of ``last_info`` (fallback, the defense's verdict) and the size of the batch it rode in.

Frames with and without the caller's current joints go in separate calls (``predict`` takes
joints for all frames or none). A call that raises (it should not: input is validated before
it is queued, and the wrappers hold the safe action on every defense fault) is retried frame
by frame, so one caller's error never reaches another.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from concurrent.futures import Future, InvalidStateError
from dataclasses import dataclass

import numpy as np

#: last_info entries too large to keep per reply (the purified frame; its pixel mask).
DROP = ("purified", "pixel_mask")


@dataclass(frozen=True)
class BatchConfig:
    """How requests are gathered into one forward pass.

    Args:
        max_batch: most frames in one ``predict`` call.
        max_wait_ms: how long the first queued frame waits for company (0 = take what is
            queued right now).
        max_queue: frames waiting at most; past it a request is refused (HTTP 429).
    """

    max_batch: int = 16
    max_wait_ms: float = 5.0
    max_queue: int = 1024

    def __post_init__(self) -> None:
        for name in ("max_batch", "max_queue"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an int >= 1, got {v!r}")
        w = self.max_wait_ms
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w) or not 0 <= w <= 1000:
            raise ValueError(f"max_wait_ms must be a number in [0, 1000], got {w!r}")


@dataclass
class Reply:
    """One frame's answer.

    Args:
        action: (D,) float32 goal joints (the safe action when the frame fell back).
        info: this frame's row of the predictor's ``last_info`` (``fallback``, ``fallback_reason``,
            and the defense's ``erased``, ``I_backdoor``, ``scores``, ``frame_score`` where it has them).
        batch_size: frames in the ``predict`` call that answered it.
    """

    action: np.ndarray
    info: dict
    batch_size: int


class QueueFull(RuntimeError):
    """More frames are waiting than ``max_queue``."""


class _Item:
    __slots__ = ("image", "instruction", "joints", "future")

    def __init__(self, image, instruction, joints):
        self.image, self.instruction, self.joints = image, instruction, joints
        self.future: Future = Future()


_STOP = object()


class Batcher:
    """Gathers frames into batches for one predictor, on one worker thread.

    Args:
        predictor: ``predict(images (N, H, W, 3), instructions, joints=None) -> (N, D)`` with
            ``last_info`` (a :class:`bera.defense.fail_closed.FailClosedPolicy`).
        config: :class:`BatchConfig`.
        on_batch: called as ``on_batch(frames, seconds)`` after each ``predict`` call (metrics).
    """

    def __init__(self, predictor, config: BatchConfig | None = None, on_batch=None):
        self.predictor = predictor
        self.config = config or BatchConfig()
        self.on_batch = on_batch
        self._queue: queue.Queue = queue.Queue(maxsize=self.config.max_queue)
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ life
    def start(self) -> "Batcher":
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, name="bera-batcher", daemon=True)
            self._thread.start()
        return self

    def close(self, timeout: float = 10.0) -> None:
        """Answer what is queued, then stop the worker."""
        if self._thread is not None:
            self._queue.put(_STOP)
            self._thread.join(timeout)
            self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def submit(self, image: np.ndarray, instruction: str, joints: np.ndarray | None = None) -> Future:
        """Queue one frame; the future resolves to its :class:`Reply` (or the error it raised).

        Args:
            image: (H, W, 3) uint8, already validated.
            instruction: its instruction.
            joints: (D,) the robot's current joints, or None.
        """
        if not self.running:
            raise RuntimeError("the batcher is not running")
        item = _Item(image, instruction, joints)
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            raise QueueFull(f"{self.config.max_queue} frames already waiting; retry later") from None
        return item.future

    # ---------------------------------------------------------------- worker
    def _collect(self, first: _Item) -> tuple[list[_Item], bool]:
        """(first + what joins it within max_wait_ms, up to max_batch; whether to stop after)."""
        items = [first]
        deadline = time.perf_counter() + self.config.max_wait_ms / 1000.0
        while len(items) < self.config.max_batch:
            left = deadline - time.perf_counter()
            try:
                nxt = self._queue.get(timeout=left) if left > 0 else self._queue.get_nowait()
            except queue.Empty:
                break
            if nxt is _STOP:
                return items, True
            items.append(nxt)
        return items, False

    def _loop(self) -> None:
        while True:
            first = self._queue.get()
            if first is _STOP:
                return
            items, stop = self._collect(first)
            for group in (
                [it for it in items if it.joints is None],
                [it for it in items if it.joints is not None],
            ):
                if group:
                    self._run(group)
            if stop:
                return

    def _run(self, items: list[_Item]) -> None:
        t0 = time.perf_counter()
        try:
            self._answer(items)
        except Exception:  # noqa: BLE001 - retried one by one so each caller gets its own outcome
            for it in items:
                try:
                    self._answer([it])
                except Exception as err:  # noqa: BLE001
                    _settle(it.future, error=err)
        if self.on_batch is not None:
            self.on_batch(len(items), time.perf_counter() - t0)

    def _answer(self, items: list[_Item]) -> None:
        images = np.stack([it.image for it in items])  # (n, H, W, 3)
        joints = None if items[0].joints is None else np.stack([it.joints for it in items])  # (n, D)
        actions = np.asarray(self.predictor.predict(images, [it.instruction for it in items], joints=joints))  # (n, D)
        info = dict(getattr(self.predictor, "last_info", None) or {})
        rows = {k: np.asarray(v) for k, v in info.items() if k not in DROP and hasattr(v, "__len__") and len(v) == len(items)}
        for i, it in enumerate(items):
            _settle(it.future, Reply(actions[i].astype(np.float32), {k: v[i] for k, v in rows.items()}, len(items)))


def _settle(future: Future, reply: Reply | None = None, error: BaseException | None = None) -> None:
    try:
        if error is not None:
            future.set_exception(error)
        else:
            future.set_result(reply)
    except InvalidStateError:  # its caller gave up (timed out) and cancelled it
        pass
