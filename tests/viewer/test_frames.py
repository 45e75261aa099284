"""The frame scheduler: renders off the caller's thread, the newest request wins, previews while
dragging and the full frame once idle, and a failed frame is delivered as its error."""

import threading
import time

from srf.errors import InputError
from srf.viewer.frames import FrameScheduler


class _Recorder:
    def __init__(self, render_s=0.05, fail_at=None):
        self.render_s = render_s
        self.fail_at = fail_at
        self.rendered = []
        self.delivered = []
        self.threads = set()
        self.lock = threading.Lock()

    def render(self, job):
        self.threads.add(threading.current_thread().name)
        time.sleep(self.render_s)
        if self.fail_at is not None and job.stamp == self.fail_at:
            raise InputError("degenerate warp")
        with self.lock:
            self.rendered.append((job.stamp, job.full))
        return job.stamp

    def deliver(self, job, result, error):
        with self.lock:
            self.delivered.append((job.stamp, job.full, result, None if error is None else str(error)))


def test_newest_request_wins_and_full_follows_idle():
    r = _Recorder(render_s=0.05)
    fs = FrameScheduler(r.render, r.deliver, idle_s=0.1)
    try:
        t0 = time.perf_counter()
        stamps = [fs.request("c", interactive=True) for _ in range(20)]  # a drag: 20 events at once
        assert time.perf_counter() - t0 < 0.05  # requests return at once
        assert fs.wait_idle(10)
        assert threading.current_thread().name not in r.threads
        # far fewer frames than requests; the last one full at the newest stamp
        assert len(r.rendered) <= 3
        assert r.rendered[-1] == (stamps[-1], True)
        assert all(not full for _, full in r.rendered[:-1])
        # a discrete change (not a drag): one full frame, no preview
        n = len(r.rendered)
        s = fs.request("c", interactive=False)
        assert fs.wait_idle(10)
        assert r.rendered[n:] == [(s, True)]
    finally:
        fs.stop()


def test_drag_renders_previews_while_it_lasts():
    r = _Recorder(render_s=0.02)
    fs = FrameScheduler(r.render, r.deliver, idle_s=0.3)
    try:
        end = time.perf_counter() + 0.5
        while time.perf_counter() < end:  # 100 Hz drag events for half a second
            fs.request("c", interactive=True)
            time.sleep(0.01)
        assert fs.wait_idle(10)
        previews = [s for s, full in r.rendered if not full]
        assert len(previews) >= 5  # the page keeps getting frames during the drag
        assert [full for _, full in r.rendered].count(True) == 1  # and one full frame after it
    finally:
        fs.stop()


def test_errors_are_delivered_and_the_next_request_renders():
    r = _Recorder(render_s=0.0, fail_at=1)
    fs = FrameScheduler(r.render, r.deliver, idle_s=0.0)
    try:
        fs.request("c")
        assert fs.wait_idle(10)
        assert r.delivered[-1][3] == "degenerate warp"
        s = fs.request("c")
        assert fs.wait_idle(10)
        assert r.delivered[-1] == (s, True, s, None)
    finally:
        fs.stop()


def test_clients_are_independent():
    r = _Recorder(render_s=0.01)
    fs = FrameScheduler(r.render, r.deliver, idle_s=0.0)
    try:
        a, b = fs.request("a"), fs.request("b")
        assert fs.wait_idle(10)
        assert {s for s, _, _, _ in r.delivered} == {a, b}
        fs.forget("a")
        assert fs.wait_idle(1)
    finally:
        fs.stop()
