"""A linear graph of stages: threads joined by bounded queues, or one thread in order.

    Graph([source, stage_a, ..., sink], queue_size=4, observer=None).run(sync=False)

The first stage is a `Source` (it produces messages); every other stage takes the
previous stage's messages one at a time and returns (or yields) zero or more messages
for the next one. Threaded mode runs one thread per stage; between two stages sits a
`queue.Queue(maxsize=queue_size)`, so a fast stage blocks on a full queue (back-pressure)
instead of piling up frames in memory. Every blocking get/put uses a short time-out and
checks the run's stop flag, so nothing waits forever. Sync mode (`--sync`) runs the same
stages in the same order in the calling thread, depth first; its outputs are identical,
which makes it the mode for tests and debugging.

Gates: stages that share a `gate` (a `StageGate`, the `Stage.gate` attribute) take turns
in threaded mode: a stage takes the gate after its input arrived and releases it before it
sends its outputs on (the wait counts as input wait); of the stages waiting, the one
furthest down the graph goes first. The model stages share one, so that two of them never
halve each other. Threads: a stage's `threads` sets torch's intra-op
threads of its thread in threaded mode (sync mode keeps the caller's), so that stages
that compute at once can split the cores instead of each spinning a team on all of them.

End of stream: after its last message the source's `finish()` outputs and then an
`EndOfStream` go down the graph; each stage runs `finish()` (to emit what it still holds,
e.g. a last partial fragment) before passing the sentinel on.

Failure: the first exception in any stage sets the stop flag; every thread leaves its
loop within one poll (50 ms) unless it is inside a long `process` call, and `run` waits
at most `stop_timeout_s` (2 s) for them before it raises `StageError(stage, index,
original)` naming the stage and the frame or fragment it was working on.

Ctrl-C: `run` (in the main thread) installs a SIGINT handler that sets a drain flag: the
source stops producing and sends `EndOfStream(interrupted=True)`, the messages in flight
finish, every stage's `finish()` runs (sinks flush), and `run` returns normally with
`interrupted=True`. A second Ctrl-C stops at once and raises KeyboardInterrupt.
"""

from __future__ import annotations

import logging
import queue
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from pipeline.gate import StageGate
from pipeline.messages import EndOfStream, message_index

log = logging.getLogger(__name__)

# How often a blocked get/put wakes up to look at the stop flag, seconds.
_POLL_S = 0.05


# --------------------------------------------------------------------------- stages


class Stage:
    """One step of the graph.

    Subclasses set `name` (unique in a graph; it names the thread, the timings, the
    recording topics and errors) and implement `process`. `process` and `finish` may
    return a list, any iterable, a generator, or None for nothing.
    """

    name: str = "stage"
    # Stages that share a gate (a lock) never process at the same time in threaded mode:
    # for compute-bound stages that each use every core (the model stages), where running
    # two at once only makes both slower (thread oversubscription). The wait for the gate
    # counts as input wait, not process time. None: no gate.
    gate: StageGate | None = None
    # Torch intra-op threads of this stage's thread in threaded mode (None: the process's
    # setting). Stage threads that compute at once share the cores: with one OpenMP team
    # of every core per thread, the teams' spinning workers take turns on the cores and
    # each parallel op waits for its descheduled workers.
    threads: int | None = None
    # Capacity of this stage's input queue in threaded mode (None: the graph's
    # `queue_size`). A compute-bound stage gains nothing from inputs waiting beyond the
    # next one; each waiting input adds its memory and a stage's time to the latency.
    input_queue_size: int | None = None

    def process(self, msg: Any) -> Iterable[Any] | None:
        """Handle one input message; returns the messages for the next stage."""
        raise NotImplementedError

    def finish(self) -> Iterable[Any] | None:
        """End of stream: the messages still held (e.g. a last partial fragment)."""
        return None

    def close(self) -> None:
        """Release resources; called once per run, also after a failure."""


class Source(Stage):
    """The first stage: produces the stream instead of taking one."""

    def messages(self) -> Iterable[Any]:
        """The stream's messages, in order (typically a generator)."""
        raise NotImplementedError

    def process(self, msg: Any) -> Iterable[Any] | None:
        raise TypeError(f"stage '{self.name}' is a source and takes no input")


class GraphObserver(Protocol):
    """What the graph reports while it runs (the recorder implements it). Called from
    the stage threads: implementations must be thread-safe."""

    def on_output(self, stage: str, msg: Any) -> None:
        """`stage` produced `msg` (before the next stage sees it)."""

    def on_timing(self, stage: str, msg: Any, process_ms: float, wait_ms: float) -> None:
        """`stage` spent `process_ms` on input `msg` (for a source: on producing it)
        after waiting `wait_ms` for it."""

    def on_fragment_done(self, fragment: int) -> None:
        """The last stage has processed fragment `fragment`."""


class StageError(RuntimeError):
    """A stage raised; `str()` is one line naming the stage, the index and the error.

    Attributes:
        stage: the stage's name.
        kind: "frame" or "fragment" (what `index` counts), or None.
        index: the frame or fragment the stage was working on; None at end of stream.
        original: the exception the stage raised (also the `__cause__`).
    """

    def __init__(self, stage: str, index: int | None, original: BaseException,
                 kind: str | None = None) -> None:
        self.stage = stage
        self.index = index
        self.kind = kind
        self.original = original
        where = f" on {kind or 'message'} {index}" if index is not None else \
            " at end of stream"
        text = str(original).strip()
        text = text.splitlines()[0] if text else ""
        super().__init__(f"stage '{stage}' failed{where}: {type(original).__name__}"
                         + (f": {text}" if text else ""))


# --------------------------------------------------------------------------- timings


@dataclass
class StageTimings:
    """Per-message timings of one stage, milliseconds (wall clock).

    Attributes:
        process_ms: time in `process` (for a source: in producing the message) per
            input message, excluding time blocked on a full downstream queue.
        wait_ms: time blocked waiting for that input (0 in sync mode and for a source).
        put_wait_ms: time blocked on a full downstream queue per output (back-pressure).
        finish_ms: time in `finish` at end of stream (the end-of-input work).
    """

    name: str
    process_ms: list[float] = field(default_factory=list)
    wait_ms: list[float] = field(default_factory=list)
    put_wait_ms: list[float] = field(default_factory=list)
    finish_ms: float = 0.0

    @property
    def calls(self) -> int:
        return len(self.process_ms)

    @property
    def total_ms(self) -> float:
        return float(sum(self.process_ms))

    @property
    def mean_ms(self) -> float:
        return self.total_ms / self.calls if self.calls else 0.0

    @property
    def max_ms(self) -> float:
        return max(self.process_ms, default=0.0)

    @property
    def mean_wait_ms(self) -> float:
        return float(sum(self.wait_ms)) / len(self.wait_ms) if self.wait_ms else 0.0


class Timings:
    """The `StageTimings` of every stage of a run, by stage name, in graph order."""

    def __init__(self, names: Sequence[str]) -> None:
        # Each entry is written by its own stage's thread only: no lock needed.
        self.stages: dict[str, StageTimings] = {n: StageTimings(n) for n in names}

    def __getitem__(self, name: str) -> StageTimings:
        return self.stages[name]

    def __iter__(self) -> Iterator[StageTimings]:
        return iter(self.stages.values())

    def to_dict(self) -> dict[str, dict[str, float]]:
        return {t.name: {"calls": t.calls, "mean_ms": t.mean_ms, "max_ms": t.max_ms,
                         "total_ms": t.total_ms, "mean_wait_ms": t.mean_wait_ms}
                for t in self}

    def summary(self) -> str:
        """A small table: calls, mean / max process ms, total s, mean input wait ms."""
        rows = [f"{'stage':<14}{'calls':>7}{'mean ms':>10}{'max ms':>10}{'total s':>9}"
                f"{'wait ms':>9}"]
        for t in self:
            rows.append(f"{t.name:<14}{t.calls:>7}{t.mean_ms:>10.1f}{t.max_ms:>10.1f}"
                        f"{t.total_ms / 1000:>9.2f}{t.mean_wait_ms:>9.1f}")
        return "\n".join(rows)


@dataclass
class RunResult:
    """What `Graph.run` returns.

    Attributes:
        outputs: the last stage's outputs in order (empty with `keep_outputs=False`).
        interrupted: the run was drained by Ctrl-C (or `request_drain`) before the
            source's end.
        timings: per-stage timings.
        queue_high_water: for each stage after the first, the most messages its input
            queue ever held (never more than `queue_size`); 0 in sync mode.
    """

    outputs: list[Any]
    interrupted: bool
    timings: Timings
    queue_high_water: dict[str, int]


# --------------------------------------------------------------------------- run state


class _Stopped(Exception):
    """Raised inside a stage thread to leave its loop when the run is stopping."""


class _Failure(Exception):
    """Sync mode: a stage raised; carries the context up through the nested calls."""

    def __init__(self, stage: str, position: tuple[str, int] | None, original: BaseException
                 ) -> None:
        super().__init__(stage)
        self.stage = stage
        self.position = position
        self.original = original


class _RunState:
    """Everything one run shares between its threads (explicit, per run)."""

    def __init__(self, names: Sequence[str], queue_sizes: Sequence[int], threaded: bool
                 ) -> None:
        self.threaded = threaded
        self.stop = threading.Event()
        self.drain = threading.Event()
        self.hard_interrupt = False
        self.interrupted = False
        self.lock = threading.Lock()
        self.error: tuple[str, tuple[str, int] | None, BaseException] | None = None
        self.stop_time: float | None = None
        self.outputs: list[Any] = []
        self.timings = Timings(names)
        # queues[i] feeds stage i + 1.
        self.queues = [queue.Queue(maxsize=n) for n in queue_sizes] if threaded else []
        self.high_water = [0 for _ in names[1:]]

    def fail(self, stage: str, position: tuple[str, int] | None, exc: BaseException
             ) -> None:
        with self.lock:
            if self.error is None:
                self.error = (stage, position, exc)
            if self.stop_time is None:
                self.stop_time = time.monotonic()
        self.stop.set()

    def halt(self) -> None:
        """Stop without an error (a second Ctrl-C)."""
        with self.lock:
            if self.stop_time is None:
                self.stop_time = time.monotonic()
        self.stop.set()


def _position(msg: Any) -> tuple[str, int] | None:
    return message_index(msg)


# --------------------------------------------------------------------------- graph


class Graph:
    """A source followed by stages, run threaded or in order (see the module docstring).

    Args:
        stages: the source first, then the stages in order; names must be unique.
        queue_size: capacity of each queue between two stages (>= 1), unless the stage
            after it sets its own `input_queue_size`.
        observer: told about outputs, timings and finished fragments (the recorder).
        keep_outputs: collect the last stage's outputs in `RunResult.outputs`; turn off
            for long runs whose last stage is not a sink.
        stop_timeout_s: after a failure, how long `run` waits for the threads.
    """

    def __init__(self, stages: Sequence[Stage], queue_size: int = 4,
                 observer: GraphObserver | None = None, keep_outputs: bool = True,
                 stop_timeout_s: float = 2.0) -> None:
        stages = list(stages)
        if not stages:
            raise ValueError("a graph needs at least one stage")
        if not isinstance(stages[0], Source):
            raise TypeError(f"the first stage must be a Source, got {type(stages[0]).__name__}")
        if any(isinstance(s, Source) for s in stages[1:]):
            raise TypeError("only the first stage may be a Source")
        names = [s.name for s in stages]
        if len(set(names)) != len(names):
            raise ValueError(f"stage names must be unique, got {names}")
        if int(queue_size) < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        bad = [s.name for s in stages if s.threads is not None and int(s.threads) < 1]
        if bad:
            raise ValueError(f"stage threads must be None or >= 1, not for {bad}")
        bad = [s.name for s in stages
               if s.input_queue_size is not None and int(s.input_queue_size) < 1]
        if bad:
            raise ValueError(f"stage input_queue_size must be None or >= 1, not for {bad}")
        self.stages = stages
        self.queue_size = int(queue_size)
        self.observer = observer
        self.keep_outputs = keep_outputs
        self.stop_timeout_s = float(stop_timeout_s)
        self._state: _RunState | None = None

    # -- control from outside (tests, embedding applications)

    def request_drain(self) -> None:
        """What Ctrl-C does: stop the source, finish what is in flight, return."""
        if self._state is not None:
            self._state.drain.set()

    def _on_sigint(self, signum: int, frame: object) -> None:
        state = self._state
        if state is None:
            raise KeyboardInterrupt
        if state.drain.is_set():
            log.warning("second interrupt: stopping now")
            state.hard_interrupt = True
            state.halt()
            if not state.threaded:
                # Sync mode runs in this thread: only an exception can stop it now.
                raise KeyboardInterrupt
            return
        log.warning("interrupt: finishing the messages in flight (Ctrl-C again to stop now)")
        state.drain.set()

    # -- running

    def run(self, sync: bool = False, handle_sigint: bool = True) -> RunResult:
        """Run the graph to the end of the stream (or a drain).

        Args:
            sync: run every stage in the calling thread, in order.
            handle_sigint: install the Ctrl-C drain handler (main thread only).
        Raises:
            StageError: a stage raised (the first failure; the others are logged).
            KeyboardInterrupt: a second Ctrl-C.
        """
        names = [s.name for s in self.stages]
        sizes = [self.queue_size if s.input_queue_size is None else int(s.input_queue_size)
                 for s in self.stages[1:]]
        state = _RunState(names, sizes, threaded=not sync)
        self._state = state
        previous = None
        install = handle_sigint and threading.current_thread() is threading.main_thread()
        if install:
            previous = signal.signal(signal.SIGINT, self._on_sigint)
        try:
            if sync:
                self._run_sync(state)
            else:
                self._run_threaded(state)
        finally:
            if install:
                signal.signal(signal.SIGINT, previous)
            self._state = None
        if state.error is not None:
            stage, position, original = state.error
            kind, index = position if position is not None else (None, None)
            raise StageError(stage, index, original, kind) from original
        if state.hard_interrupt:
            raise KeyboardInterrupt
        high = {names[i + 1]: h for i, h in enumerate(state.high_water)}
        return RunResult(state.outputs, state.interrupted, state.timings, high)

    # -- shared per-message work

    def _emit(self, state: _RunState, i: int, out: Any, send: Callable[[Any], None]
              ) -> None:
        if self.observer is not None:
            self.observer.on_output(self.stages[i].name, out)
        if i == len(self.stages) - 1:
            if self.keep_outputs:
                state.outputs.append(out)
        else:
            send(out)

    def _drive(self, state: _RunState, i: int, result: Iterable[Any] | None,
               send: Callable[[Any], None]) -> float:
        """Pull a stage's outputs and pass each on; returns seconds spent in the stage
        (time inside `send`, i.e. downstream or blocked on a queue, is excluded)."""
        if result is None:
            return 0.0
        spent = 0.0
        it = iter(result)
        while True:
            t0 = time.perf_counter()
            try:
                out = next(it)
            except StopIteration:
                spent += time.perf_counter() - t0
                return spent
            spent += time.perf_counter() - t0
            self._emit(state, i, out, send)

    def _after_process(self, state: _RunState, i: int, msg: Any, seconds: float,
                       wait_ms: float) -> None:
        stage = self.stages[i]
        ms = seconds * 1000.0
        t = state.timings[stage.name]
        t.process_ms.append(ms)
        t.wait_ms.append(wait_ms)
        if self.observer is not None:
            self.observer.on_timing(stage.name, msg, ms, wait_ms)
            position = _position(msg)
            if i == len(self.stages) - 1 and position is not None and position[0] == "fragment":
                self.observer.on_fragment_done(position[1])

    def _process(self, state: _RunState, i: int, msg: Any, wait_ms: float,
                 send: Callable[[Any], None]) -> None:
        stage = self.stages[i]
        gate = stage.gate if state.threaded else None
        if gate is None:
            t0 = time.perf_counter()
            result = stage.process(msg)
            seconds = time.perf_counter() - t0
        else:
            wait_ms += self._acquire(state, gate, priority=i)
            result = None
            try:
                t0 = time.perf_counter()
                # Materialised under the gate: a generator would otherwise compute outside
                # it. Sending happens after the release, so a stage blocked on a full
                # queue never holds the gate another stage needs (no deadlock).
                result = stage.process(msg)
                result = list(result) if result is not None else None
                seconds = time.perf_counter() - t0
            finally:
                nxt = i + 1 if i + 1 < len(self.stages) and \
                    self.stages[i + 1].gate is gate else None
                gate.release(expect=nxt, count=len(result) if isinstance(result, list) else 0)
        seconds += self._drive(state, i, result, send)
        self._after_process(state, i, msg, seconds, wait_ms)

    def _acquire(self, state: _RunState, gate: StageGate, priority: int) -> float:
        """Take `gate` (stage `priority` = its index: downstream first), polling the stop
        flag; returns the ms waited."""
        t0 = time.perf_counter()
        if not gate.acquire(priority, cancelled=state.stop.is_set):
            raise _Stopped
        return (time.perf_counter() - t0) * 1000.0

    def _produce(self, state: _RunState, source_iter: Iterator[Any]) -> tuple[Any, bool]:
        """The source's next message, timed and reported; (None, False) at its end."""
        t0 = time.perf_counter()
        try:
            msg = next(source_iter)
        except StopIteration:
            return None, False
        seconds = time.perf_counter() - t0
        self._after_process(state, 0, msg, seconds, 0.0)
        return msg, True

    # -- threaded mode

    def _run_threaded(self, state: _RunState) -> None:
        threads = [threading.Thread(target=self._thread_main, args=(state, i),
                                    name=f"eprecon-{s.name}", daemon=True)
                   for i, s in enumerate(self.stages)]
        for t in threads:
            t.start()
        try:
            while True:
                alive = [t for t in threads if t.is_alive()]
                if not alive:
                    break
                if state.stop_time is not None and \
                        time.monotonic() > state.stop_time + self.stop_timeout_s:
                    # A stage stuck in a long call cannot be interrupted; its thread is a
                    # daemon, so it does not keep the process alive.
                    log.error("stages still running %.1f s after the stop: %s",
                              self.stop_timeout_s, ", ".join(t.name for t in alive))
                    break
                alive[0].join(timeout=_POLL_S)
        except BaseException as exc:
            # KeyboardInterrupt without our handler, or anything else in this thread.
            state.fail("graph", None, exc)
            deadline = time.monotonic() + self.stop_timeout_s
            for t in threads:
                t.join(timeout=max(0.0, deadline - time.monotonic()))
            raise

    def _thread_main(self, state: _RunState, i: int) -> None:
        stage = self.stages[i]
        position: list[tuple[str, int] | None] = [None]
        try:
            if stage.threads is not None:
                import torch  # only stages that ask for it: the graph itself needs no torch

                # Per thread: OpenMP's and MKL's thread counts are the calling thread's.
                torch.set_num_threads(int(stage.threads))
            if i == 0:
                self._source_loop(state, position)
            else:
                self._stage_loop(state, i, position)
        except _Stopped:
            pass
        except BaseException as exc:
            state.fail(stage.name, position[0], exc)
        finally:
            try:
                stage.close()
            except BaseException as exc:
                state.fail(stage.name, None, exc)

    def _put(self, state: _RunState, i: int, msg: Any) -> None:
        """Put `msg` on the queue after stage i, waiting while it is full."""
        q = state.queues[i]
        t0 = time.perf_counter()
        while True:
            if state.stop.is_set():
                raise _Stopped
            try:
                q.put(msg, timeout=_POLL_S)
                break
            except queue.Full:
                continue
        state.timings[self.stages[i].name].put_wait_ms.append(
            (time.perf_counter() - t0) * 1000.0)
        size = q.qsize()
        if size > state.high_water[i]:
            state.high_water[i] = size

    def _get(self, state: _RunState, i: int) -> tuple[Any, float]:
        """The next message for stage i (> 0) and the ms waited for it."""
        q = state.queues[i - 1]
        t0 = time.perf_counter()
        while True:
            if state.stop.is_set():
                raise _Stopped
            try:
                msg = q.get(timeout=_POLL_S)
                return msg, (time.perf_counter() - t0) * 1000.0
            except queue.Empty:
                continue

    def _source_loop(self, state: _RunState, position: list) -> None:
        source = self.stages[0]
        assert isinstance(source, Source)

        def send(msg: Any) -> None:
            self._put(state, 0, msg)

        position[0] = ("frame", 0)
        it = iter(source.messages())
        try:
            produced = 0
            while True:
                if state.stop.is_set():
                    raise _Stopped
                if state.drain.is_set():
                    state.interrupted = True
                    break
                # The frame being produced, should producing it fail.
                position[0] = ("frame", produced)
                msg, ok = self._produce(state, it)
                if not ok:
                    break
                position[0] = _position(msg)
                produced += 1
                self._emit(state, 0, msg, send)
            position[0] = None
            self._drive(state, 0, source.finish(), send)
            if len(self.stages) > 1:
                self._put(state, 0, EndOfStream(interrupted=state.interrupted))
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()

    def _stage_loop(self, state: _RunState, i: int, position: list) -> None:
        stage = self.stages[i]
        last = i == len(self.stages) - 1

        def send(msg: Any) -> None:
            self._put(state, i, msg)

        while True:
            msg, waited = self._get(state, i)
            if isinstance(msg, EndOfStream):
                position[0] = None
                t0 = time.perf_counter()
                result = stage.finish()
                spent = time.perf_counter() - t0 + self._drive(state, i, result, send)
                state.timings[stage.name].finish_ms = 1000.0 * spent
                if not last:
                    self._put(state, i, msg)
                return
            position[0] = _position(msg)
            self._process(state, i, msg, waited, send)

    # -- sync mode

    def _run_sync(self, state: _RunState) -> None:
        source = self.stages[0]
        assert isinstance(source, Source)
        it: Iterator[Any] | None = None
        try:
            try:
                produced = 0
                try:
                    it = iter(source.messages())
                except BaseException as exc:
                    if isinstance(exc, KeyboardInterrupt):
                        raise
                    raise _Failure(source.name, ("frame", 0), exc) from exc
                while True:
                    if state.drain.is_set():
                        state.interrupted = True
                        break
                    position: tuple[str, int] | None = ("frame", produced)
                    try:
                        msg, ok = self._produce(state, it)
                        if not ok:
                            break
                        position = _position(msg)
                        produced += 1
                        self._emit(state, 0, msg, lambda m: self._deliver(state, 1, m))
                    except _Failure:
                        raise
                    except BaseException as exc:
                        if isinstance(exc, KeyboardInterrupt):
                            raise
                        raise _Failure(source.name, position, exc) from exc
                for i, stage in enumerate(self.stages):
                    try:
                        t0 = time.perf_counter()
                        result = stage.finish()
                        spent = time.perf_counter() - t0 + self._drive(
                            state, i, result, lambda m, i=i: self._deliver(state, i + 1, m))
                        state.timings[stage.name].finish_ms = 1000.0 * spent
                    except _Failure:
                        raise
                    except BaseException as exc:
                        if isinstance(exc, KeyboardInterrupt):
                            raise
                        raise _Failure(stage.name, None, exc) from exc
            except _Failure as failure:
                state.fail(failure.stage, failure.position, failure.original)
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                try:
                    close()
                except BaseException as exc:
                    state.fail(source.name, None, exc)
            for stage in self.stages:
                try:
                    stage.close()
                except BaseException as exc:
                    state.fail(stage.name, None, exc)

    def _deliver(self, state: _RunState, i: int, msg: Any) -> None:
        """Sync mode: stage i processes `msg`, its outputs go on depth first."""
        stage = self.stages[i]
        try:
            self._process(state, i, msg, 0.0, lambda m: self._deliver(state, i + 1, m))
        except _Failure:
            raise
        except BaseException as exc:
            if isinstance(exc, KeyboardInterrupt):
                raise
            raise _Failure(stage.name, _position(msg), exc) from exc
