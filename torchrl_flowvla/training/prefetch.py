"""A batch source drawn one batch ahead in a background thread (the Trainer's ``prefetch``)."""

from __future__ import annotations

import queue
import threading

__all__ = ["Prefetcher"]


class Prefetcher:
    """Draws batches in a background thread, one ahead; each comes with the source's state
    after it was drawn, so a checkpoint resumes exactly after the last consumed batch."""

    def __init__(self, source, enabled: bool) -> None:
        self.source, self.enabled = source, enabled
        self._queue: queue.Queue = queue.Queue(maxsize=2)
        self._stop = threading.Event()
        self._thread = None
        if enabled:
            self._thread = threading.Thread(target=self._run, daemon=True)
            self._thread.start()

    def _draw(self):
        batch = self.source.sample()
        state = self.source.state_dict() if hasattr(self.source, "state_dict") else {}
        return batch, state

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                item = self._draw()
            except BaseException as err:  # noqa: BLE001 - re-raised in the consumer
                item = err
            while not self._stop.is_set():
                try:
                    self._queue.put(item, timeout=0.1)
                    break
                except queue.Full:
                    continue
            if isinstance(item, BaseException):
                return

    def next(self):
        if not self.enabled:
            return self._draw()
        item = self._queue.get()
        if isinstance(item, BaseException):
            raise item
        return item

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
