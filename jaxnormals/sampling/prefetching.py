"""Background prefetch: any iterator's items produced ahead of time in a daemon thread."""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterable
from typing import Any

from jaxnormals.errors import InputError

_END = object()


class _Failure:
    def __init__(self, exc: BaseException):
        self.exc = exc


class Prefetcher:
    """Iterator that pulls items from a source iterator in a daemon thread.

    Use as ``with prefetch(it) as batches: for batch in batches: ...`` or call
    :meth:`close` when stopping early. An exception raised by the source is re-raised
    in the consumer at the position where it happened.
    """

    def __init__(self, iterator: Iterable[Any], *, size: int = 2):
        if size < 1:
            raise InputError(f"prefetch size must be >= 1, got {size}")
        self._source = iter(iterator)
        self._queue: queue.Queue = queue.Queue(maxsize=size)
        self._stop = threading.Event()
        self._done = False
        self._thread = threading.Thread(target=self._work, name="jaxnormals-prefetch",
                                        daemon=True)
        self._thread.start()

    def _put(self, item: Any) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def _work(self) -> None:
        try:
            for item in self._source:
                if not self._put(item):
                    return
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer
            self._put(_Failure(exc))
            return
        self._put(_END)

    def __iter__(self) -> Prefetcher:
        return self

    def __next__(self) -> Any:
        if self._done:
            raise StopIteration
        item = self._queue.get()
        if item is _END:
            self.close()
            raise StopIteration
        if isinstance(item, _Failure):
            self.close()
            raise item.exc
        return item

    def close(self) -> None:
        """Stops the worker thread and waits for it (idempotent)."""
        self._done = True
        self._stop.set()
        while True:  # unblock a worker waiting on a full queue
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break
        self._thread.join()

    def __enter__(self) -> Prefetcher:
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()


def prefetch(iterator: Iterable[Any], *, size: int = 2) -> Prefetcher:
    """Produces the items of ``iterator`` ahead of time in a background daemon thread.

    Args:
      iterator: any iterable (e.g. :class:`TrainBatches`).
      size: how many items may wait in the bounded queue.
    Returns:
      a :class:`Prefetcher`: an iterator and context manager; ``close()`` stops it.
    """
    return Prefetcher(iterator, size=size)
