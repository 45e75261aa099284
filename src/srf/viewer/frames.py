"""The viewer's frame scheduler: rendering off the UI thread, the newest request wins, and
progressive refinement.

The page's callbacks only *mark* a client as wanting a new frame (:meth:`FrameScheduler.request`)
and return at once. One render thread takes the work: for a client whose scene changed it renders
what the scene is *now* (requests made while a frame was rendering collapse into one), at the
preview scale while the user is dragging (an interactive request) and at full resolution once the
client has been idle for ``idle_s``. A render that fails (an invalid pose, a degenerate warp)
is delivered as the error, and the next request renders again.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

__all__ = ["FrameScheduler", "Job"]


@dataclass
class _Client:
    stamp: int = 0  # the newest request
    interactive: bool = False  # whether that request came from a drag
    changed_at: float = 0.0  # when it came (perf_counter)
    pending_since: float = 0.0  # the oldest request no frame shows yet (latency)
    preview_done: int = 0  # the newest stamp a frame (any scale) was rendered for
    full_done: int = 0  # the newest stamp a full frame was rendered for


@dataclass
class Job:
    """One frame to render: the client, full resolution or the preview, the request's stamp and
    when it was asked (perf_counter seconds)."""

    client: Any
    full: bool
    stamp: int
    asked_at: float


class FrameScheduler:
    """``render(job) -> result`` runs on the scheduler's thread; ``deliver(job, result,
    error)`` gets each result (or the exception a render raised) on that thread too."""

    def __init__(self, render: Callable[[Job], Any], deliver: Callable[[Job, Any, BaseException | None], None],
                 idle_s: float = 0.25):
        self._render = render
        self._deliver = deliver
        self.idle_s = float(idle_s)
        self._clients: dict[Any, _Client] = {}
        self._stamp = 0
        self._cond = threading.Condition()
        self._stop = False
        self.busy = False
        self._thread = threading.Thread(target=self._loop, name="srf-view-render", daemon=True)
        self._thread.start()

    def request(self, client, interactive: bool = False) -> int:
        """``client`` needs a new frame (the scene or its camera changed); ``interactive``: a
        drag is in progress (a preview now, the full frame when it stops). Returns the stamp."""
        with self._cond:
            self._stamp += 1
            c = self._clients.setdefault(client, _Client())
            now = time.perf_counter()
            if c.preview_done >= c.stamp:
                c.pending_since = now
            c.stamp = self._stamp
            c.interactive = interactive
            c.changed_at = now
            self._cond.notify()
            return self._stamp

    def forget(self, client) -> None:
        with self._cond:
            self._clients.pop(client, None)

    def stop(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify()
        self._thread.join(timeout=10)

    def wait_idle(self, timeout: float = 60.0) -> bool:
        """Block until every client's newest request has its full frame (tests, benchmarks)."""
        end = time.perf_counter() + timeout
        with self._cond:
            while any(c.full_done < c.stamp for c in self._clients.values()) or self.busy:
                left = end - time.perf_counter()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.05))
        return True

    def _next(self) -> tuple[Job | None, float | None]:
        """The next job, or None and how long to wait (None: until a request)."""
        now = time.perf_counter()
        wait = None
        for client, c in self._clients.items():
            if c.preview_done < c.stamp:
                full = not c.interactive
                return Job(client, full, c.stamp, c.pending_since), None
            if c.full_done < c.stamp:
                due = c.changed_at + self.idle_s
                if now >= due:
                    return Job(client, True, c.stamp, c.changed_at), None
                wait = due - now if wait is None else min(wait, due - now)
        return None, wait

    def _loop(self) -> None:
        while True:
            with self._cond:
                while True:
                    if self._stop:
                        return
                    job, wait = self._next()
                    if job is not None:
                        break
                    self._cond.wait(wait)
                self.busy = True
            result = error = None
            try:
                result = self._render(job)
            except Exception as e:  # a failed frame is the page's message, not the server's end
                error = e
            with self._cond:
                c = self._clients.get(job.client)
                if c is not None:
                    c.preview_done = max(c.preview_done, job.stamp)
                    if job.full or error is not None:
                        c.full_done = max(c.full_done, job.stamp)
            try:
                self._deliver(job, result, error)
            finally:
                with self._cond:
                    self.busy = False
                    self._cond.notify_all()
