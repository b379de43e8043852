"""Dynamic batching of concurrent sampling requests into shared forward passes.

Requests enter a bounded queue (full ⇒ :class:`QueueFull`, the route's 429). One dispatcher task
takes the oldest waiting request, waits ``window_s`` for others, and gathers every waiting request
with the same :class:`~services.prior.sampling.serving.BatchKey` (model, preset, length, guided) up to
``max_samples`` rows; requests of other keys keep their place for the next pass. The pass itself
(``serving.run_batch``) runs on one worker thread, so the event loop stays free and passes do not
compete for the CPU. Each request's future gets its :class:`~services.prior.sampling.serving.BatchOutcome`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

from services.prior.sampling.serving import BatchOutcome, Prepared

__all__ = ["DynamicBatcher", "QueueFull"]

logger = logging.getLogger(__name__)

RunBatch = Callable[[Sequence[Prepared]], list[BatchOutcome]]
"""``run(items) -> outcomes``: one shared pass over items of one key."""


class QueueFull(Exception):
    """The waiting queue is at its bound."""


@dataclass
class _Waiting:
    item: Prepared
    future: asyncio.Future[BatchOutcome]


class DynamicBatcher:
    """Gathers requests into shared passes.

    Args:
        run: Executes one pass (called on the batcher's worker thread).
        window_s: How long the first request of a pass waits for company, s.
        max_samples: Most rows in one pass (a request larger than this runs alone).
        max_queue: Most requests waiting; beyond it :meth:`submit` raises :class:`QueueFull`.
        on_batch: Called with (samples, requests) of each pass (metrics).
    """

    def __init__(
        self,
        run: RunBatch,
        window_s: float,
        max_samples: int,
        max_queue: int,
        on_batch: Callable[[int, int], None] | None = None,
    ) -> None:
        self.run = run
        self.window_s = window_s
        self.max_samples = max_samples
        self.max_queue = max_queue
        self.on_batch = on_batch
        self._waiting: list[_Waiting] = []
        self._wake: asyncio.Event | None = None
        self._task: asyncio.Task[None] | None = None
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="prior-sample")

    @property
    def depth(self) -> int:
        """Requests waiting for a pass."""
        return len(self._waiting)

    def start(self) -> None:
        """Start the dispatcher on the running loop."""
        self._wake = asyncio.Event()
        self._task = asyncio.get_running_loop().create_task(self._dispatch(), name="prior-batcher")

    async def stop(self) -> None:
        """Stop the dispatcher; waiting requests get a ``RuntimeError``."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        for w in self._waiting:
            if not w.future.done():
                w.future.set_exception(RuntimeError("the server is shutting down"))
        self._waiting.clear()
        self._executor.shutdown(wait=False, cancel_futures=True)

    async def submit(self, item: Prepared) -> BatchOutcome:
        """Queue one request and wait for its share of a pass.

        Raises:
            QueueFull: ``max_queue`` requests are already waiting.
        """
        if self._wake is None:
            raise RuntimeError("batcher not started")
        if len(self._waiting) >= self.max_queue:
            raise QueueFull
        future: asyncio.Future[BatchOutcome] = asyncio.get_running_loop().create_future()
        self._waiting.append(_Waiting(item, future))
        self._wake.set()
        return await future

    def _take(self) -> list[_Waiting]:
        """The oldest waiting request and every later one of its key that fits."""
        first = self._waiting[0]
        key, rows, taken = first.item.key, 0, []
        for w in self._waiting:
            if w.future.cancelled():
                taken.append(w)  # dropped below
                continue
            if w.item.key == key and (not taken or rows + w.item.num_samples <= self.max_samples):
                taken.append(w)
                rows += w.item.num_samples
        for w in taken:
            self._waiting.remove(w)
        return [w for w in taken if not w.future.cancelled()]

    async def _dispatch(self) -> None:
        assert self._wake is not None
        loop = asyncio.get_running_loop()
        while True:
            if not self._waiting:
                self._wake.clear()
                await self._wake.wait()
                continue
            if self.window_s > 0:
                await asyncio.sleep(self.window_s)
            batch = self._take()
            if not batch:
                continue
            items = [w.item for w in batch]
            try:
                outcomes = await loop.run_in_executor(self._executor, self.run, items)
            except Exception as exc:  # one failing pass fails its requests, not the server
                logger.exception("sampling pass of %d request(s) failed", len(batch))
                for w in batch:
                    if not w.future.done():
                        w.future.set_exception(exc)
                continue
            if self.on_batch is not None:
                self.on_batch(sum(i.num_samples for i in items), len(items))
            for w, out in zip(batch, outcomes, strict=True):
                if not w.future.done():
                    w.future.set_result(out)
