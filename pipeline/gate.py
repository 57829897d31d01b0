"""The gate that compute-bound stages of a graph take turns on (`Stage.gate`)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

# How often a waiter looks at its `cancelled` callback, seconds.
_POLL_S = 0.05


class StageGate:
    """A lock that stages take turns on, the stage furthest down the graph first.

    With a plain lock whichever waiter happens to win runs next. On a saturated lane (the
    model stages and the fusion on one gate) the first stage wins often enough to run a
    queue's worth of fragments ahead: every queue between the gated stages fills with
    fragments' tensors (a looped walk, 2026-12-25: all six queues at their bound of 4),
    and each fragment's scene update waits behind them. Downstream first, the lane
    finishes fragment k before it starts fragment k + 1: the same work, one fragment in
    flight, each update as early as the lane allows (on that walk, with the lane's inputs
    at one, 5.3 s after the fragment's last keyframe, against 16.9 s by priority alone).

    A stage that hands its outputs to the next gated stage says so when it releases
    (`release(expect=...)`): the next stage's thread has yet to wake and ask, and until it
    does, its claim keeps the stage upstream from taking the gate back first.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition(threading.Lock())
        self._held = False
        # Priorities of the threads waiting now (one entry per waiting thread).
        self._waiting: list[int] = []
        # Announced acquisitions not yet made, per priority.
        self._claims: dict[int, int] = {}

    def _first(self) -> int:
        return max([*self._waiting, *(p for p, n in self._claims.items() if n > 0)])

    def acquire(self, priority: int = 0, timeout: float | None = None,
                cancelled: Callable[[], bool] | None = None) -> bool:
        """Wait until the gate is free and no waiter or claim of a higher `priority`
        is pending, then take it. Returns False (without the gate) after `timeout`
        seconds (None: no limit) or as soon as `cancelled()` is true (polled every
        50 ms)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            if self._claims.get(priority, 0) > 0:
                self._claims[priority] -= 1   # the acquisition announced for this stage
            self._waiting.append(priority)
            try:
                while self._held or priority < self._first():
                    if cancelled is not None and cancelled():
                        return False
                    left = _POLL_S if deadline is None else min(_POLL_S,
                                                                deadline - time.monotonic())
                    if left <= 0:
                        return False
                    self._cond.wait(left)
                self._held = True
                return True
            finally:
                self._waiting.remove(priority)
                # A waiter that leaves may unblock one of lower priority.
                self._cond.notify_all()

    def release(self, expect: int | None = None, count: int = 1) -> None:
        """Free the gate; `expect`: the priority of a stage that will ask for it `count`
        more times (the gated stage the outputs go to), served before any lower."""
        with self._cond:
            if not self._held:
                raise RuntimeError("release of a StageGate that is not held")
            self._held = False
            if expect is not None and count > 0:
                self._claims[expect] = self._claims.get(expect, 0) + int(count)
            self._cond.notify_all()
