"""The stage graph: order, back-pressure, sync == threaded, failures, Ctrl-C."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import threading
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import pytest

from pipeline.gate import StageGate
from pipeline.graph import Graph, Source, Stage, StageError
from pipeline.messages import EndOfStream

REPO = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class Msg:
    index: int
    value: int = 0
    timestamp_s: float = 0.0


@dataclass(frozen=True)
class FragMsg:
    fragment: int
    timestamp_s: float = 0.0


class Counter(Source):
    name = "source"

    def __init__(self, n: int, delay_s: float = 0.0, log: list | None = None) -> None:
        self.n = n
        self.delay_s = delay_s
        self.log = log
        self.closed = False

    def messages(self):
        for i in range(self.n):
            if self.delay_s:
                time.sleep(self.delay_s)
            if self.log is not None:
                self.log.append(("produced", i))
            yield Msg(i, i)

    def close(self) -> None:
        self.closed = True


class Endless(Source):
    name = "source"

    def messages(self):
        i = 0
        while True:
            yield Msg(i, i)
            i += 1


class Fan(Stage):
    """Each input -> two outputs; a generator, to cover that form of `process`."""

    name = "fan"

    def process(self, msg):
        yield Msg(msg.index, msg.value * 10)
        yield Msg(msg.index, msg.value * 10 + 1)


class Jitter(Stage):
    """Sleeps a message-dependent time, so threads interleave differently."""

    name = "jitter"

    def process(self, msg):
        time.sleep(0.001 * (msg.value % 3))
        return [msg]


class Batch(Stage):
    """Groups 3 inputs into one fragment; emits the partial group at end of stream."""

    name = "batch"

    def __init__(self) -> None:
        self.pending: list[int] = []
        self.fragment = 0
        self.finished = False

    def _emit(self):
        out = FragMsg(self.fragment)
        self.fragment += 1
        self.pending = []
        return out

    def process(self, msg):
        self.pending.append(msg.value)
        return [self._emit()] if len(self.pending) == 3 else []

    def finish(self):
        self.finished = True
        return [self._emit()] if self.pending else []


class Collect(Stage):
    name = "sink"

    def __init__(self, delay_s: float = 0.0, log: list | None = None) -> None:
        self.seen: list = []
        self.delay_s = delay_s
        self.log = log
        self.closed = False

    def process(self, msg):
        if self.delay_s:
            time.sleep(self.delay_s)
        if self.log is not None:
            self.log.append(("consumed", getattr(msg, "index", None)))
        self.seen.append(msg)
        return [msg]

    def close(self) -> None:
        self.closed = True


class Boom(Stage):
    name = "boom"

    def __init__(self, at: int, fragment: bool = False) -> None:
        self.at = at
        self.fragment = fragment

    def process(self, msg):
        key = msg.fragment if self.fragment else msg.index
        if key == self.at:
            raise ValueError("bad input\nsecond line of detail")
        return [msg]


class Stuck(Stage):
    """Blocks on an event far longer than the stop time-out."""

    name = "stuck"

    def __init__(self) -> None:
        self.release = threading.Event()

    def process(self, msg):
        if msg.index == 3:
            self.release.wait(30)
        return [msg]


class Observer:
    def __init__(self) -> None:
        self.outputs: list[tuple[str, object]] = []
        self.timings: list[tuple[str, float]] = []
        self.done: list[int] = []
        self.lock = threading.Lock()

    def on_output(self, stage, msg):
        with self.lock:
            self.outputs.append((stage, msg))

    def on_timing(self, stage, msg, process_ms, wait_ms):
        with self.lock:
            self.timings.append((stage, process_ms))

    def on_fragment_done(self, fragment):
        with self.lock:
            self.done.append(fragment)


def _threads() -> set[threading.Thread]:
    return set(threading.enumerate())


def test_order_preserved_threaded():
    before = _threads()
    result = Graph([Counter(60), Fan(), Jitter(), Collect()], queue_size=2).run()
    values = [m.value for m in result.outputs]
    assert values == [v for i in range(60) for v in (10 * i, 10 * i + 1)]
    assert not result.interrupted
    assert _threads() == before


@pytest.mark.parametrize("queue_size", [1, 3])
def test_back_pressure_bounds_the_queues(queue_size):
    # A fast source and a slow sink: the source may run ahead by at most what the
    # queues and the stages in between can hold.
    log: list = []
    lock = threading.Lock()

    class Logged(list):
        def append(self, item):
            with lock:
                super().append(item)

    log = Logged()
    graph = Graph([Counter(40, log=log), Jitter(), Collect(delay_s=0.004, log=log)],
                  queue_size=queue_size)
    result = graph.run()
    assert len(result.outputs) == 40
    assert all(h <= queue_size for h in result.queue_high_water.values())
    assert max(result.queue_high_water.values()) >= 1
    produced = consumed = lead = 0
    for kind, _ in log:
        produced += kind == "produced"
        consumed += kind == "consumed"
        lead = max(lead, produced - consumed)
    # Two queues, one message inside each of jitter and sink, one being produced.
    assert lead <= 2 * queue_size + 3


def test_sync_and_threaded_give_identical_outputs():
    def build():
        return [Counter(20), Fan(), Jitter(), Batch(), Collect()]

    threaded = Graph(build(), queue_size=2).run(sync=False)
    stages = build()
    sync = Graph(stages, queue_size=2).run(sync=True)
    assert [m.fragment for m in threaded.outputs] == [m.fragment for m in sync.outputs]
    assert len(sync.outputs) == 14  # 40 messages in threes: 13 full + 1 partial
    assert stages[3].finished and stages[-1].closed and stages[0].closed
    assert sync.timings["fan"].calls == 20 and threaded.timings["batch"].calls == 40
    assert sync.queue_high_water == {"fan": 0, "jitter": 0, "batch": 0, "sink": 0}


def test_observer_sees_outputs_timings_and_finished_fragments():
    obs = Observer()
    Graph([Counter(7), Batch(), Collect()], observer=obs).run()
    stages = [s for s, _ in obs.outputs]
    assert stages.count("source") == 7 and stages.count("batch") == 3
    assert stages.count("sink") == 3
    assert obs.done == [0, 1, 2]
    assert {s for s, _ in obs.timings} == {"source", "batch", "sink"}


@pytest.mark.parametrize("sync", [False, True])
def test_middle_stage_failure_names_stage_and_frame(sync):
    before = _threads()
    t0 = time.monotonic()
    with pytest.raises(StageError) as info:
        Graph([Endless(), Fan(), Boom(at=5), Collect()], queue_size=2).run(sync=sync)
    elapsed = time.monotonic() - t0
    err = info.value
    assert elapsed < 2.0
    assert err.stage == "boom" and err.index == 5 and err.kind == "frame"
    assert str(err) == "stage 'boom' failed on frame 5: ValueError: bad input"
    assert isinstance(err.__cause__, ValueError)
    assert _threads() == before


@pytest.mark.parametrize("sync", [False, True])
def test_failure_on_a_fragment_is_named_by_fragment(sync):
    with pytest.raises(StageError, match=r"stage 'boom' failed on fragment 2: ValueError"):
        Graph([Counter(30), Batch(), Boom(at=2, fragment=True), Collect()]).run(sync=sync)


def test_failure_in_the_source_and_at_end_of_stream():
    class BadSource(Source):
        name = "capture"

        def messages(self):
            yield Msg(0)
            yield Msg(1)
            raise OSError("disk gone")

    class BadFinish(Stage):
        name = "flush"

        def process(self, msg):
            return [msg]

        def finish(self):
            raise RuntimeError("cannot flush")

    with pytest.raises(StageError, match=r"^stage 'capture' failed on frame 2: OSError: "
                                         r"disk gone$"):
        Graph([BadSource(), Collect()]).run()
    for sync in (False, True):
        with pytest.raises(StageError, match=r"stage 'flush' failed at end of stream"):
            Graph([Counter(3), BadFinish(), Collect()]).run(sync=sync)


def test_a_stages_finish_is_timed():
    class SlowFinish(Stage):
        name = "slow"

        def process(self, msg):
            return [msg]

        def finish(self):
            time.sleep(0.05)
            return [Msg(99)]

    for sync in (False, True):
        result = Graph([Counter(3), SlowFinish(), Collect()]).run(sync=sync)
        assert result.timings["slow"].finish_ms >= 45
        assert result.timings["slow"].calls == 3  # the finish is not a process call


def test_a_stuck_stage_does_not_hang_the_run():
    stuck = Stuck()
    t0 = time.monotonic()
    with pytest.raises(StageError, match="boom"):
        Graph([Counter(50), Boom(at=1), stuck, Collect()], stop_timeout_s=0.5).run()
    assert time.monotonic() - t0 < 2.0
    stuck.release.set()


def test_request_drain_stops_the_source_and_finishes():
    class Drainer(Stage):
        name = "drainer"

        def __init__(self) -> None:
            self.graph: Graph | None = None

        def process(self, msg):
            if msg.index == 4 and self.graph is not None:
                self.graph.request_drain()
            return [msg]

    for sync in (False, True):
        drainer = Drainer()
        batch = Batch()
        graph = Graph([Endless(), drainer, batch, Collect()], queue_size=1)
        drainer.graph = graph
        result = graph.run(sync=sync)
        assert result.interrupted
        assert batch.finished
        n = sum(1 for _ in result.outputs)
        assert 2 <= n <= 4  # the messages in flight when the drain began, in threes


def test_graph_validation():
    with pytest.raises(TypeError, match="Source"):
        Graph([Collect()])
    with pytest.raises(ValueError, match="unique"):
        Graph([Counter(1), Collect(), Collect()])
    with pytest.raises(ValueError, match="queue_size"):
        Graph([Counter(1)], queue_size=0)


def test_source_only_graph_and_end_of_stream_sentinel():
    result = Graph([Counter(3)]).run()
    assert [m.index for m in result.outputs] == [0, 1, 2]
    assert EndOfStream().interrupted is False


_SIGINT_SCRIPT = textwrap.dedent("""
    import json, signal, sys, time
    from dataclasses import dataclass
    from pipeline.graph import Graph, Source, Stage

    # A process started in the background by a non-interactive shell (nohup ... &, some
    # CI runners) inherits SIGINT ignored, and Python then installs no handler: start
    # from the interactive default, which the graph must restore.
    signal.signal(signal.SIGINT, signal.default_int_handler)

    @dataclass(frozen=True)
    class Msg:
        index: int

    class Endless(Source):
        name = "source"
        def messages(self):
            i = 0
            while True:
                yield Msg(i)
                i += 1

    class Slow(Stage):
        name = "slow"
        def __init__(self, signals):
            self.signals = signals
            self.finished = False
        def process(self, msg):
            if msg.index == 5:
                for _ in range(self.signals):
                    signal.raise_signal(signal.SIGINT)
                    time.sleep(0.2)
            time.sleep(0.01)
            return [msg]
        def finish(self):
            self.finished = True
            return []

    out = {}
    for sync in (False, True):
        slow = Slow(1)
        r = Graph([Endless(), slow], queue_size=2).run(sync=sync)
        out["sync" if sync else "threaded"] = {
            "interrupted": r.interrupted, "n": len(r.outputs), "finished": slow.finished,
            "handler_restored": signal.getsignal(signal.SIGINT) is signal.default_int_handler}
    try:
        Graph([Endless(), Slow(2)], queue_size=2).run()
        out["second"] = "returned"
    except KeyboardInterrupt:
        out["second"] = "KeyboardInterrupt"
    print(json.dumps(out))
""")


def test_sigint_drains_and_returns_interrupted():
    proc = subprocess.run([sys.executable, "-c", _SIGINT_SCRIPT], cwd=REPO, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    for mode in ("threaded", "sync"):
        assert out[mode]["interrupted"] and out[mode]["finished"]
        assert out[mode]["handler_restored"]
        # Frames 0..5 are in flight or done when the signal comes; a few more may be
        # queued (threaded), none after the drain.
        assert 6 <= out[mode]["n"] <= 12, out
    assert out["second"] == "KeyboardInterrupt"


@pytest.mark.parametrize("sync", [False, True])
def test_a_failing_observer_stops_the_run_like_a_stage(sync):
    class Full(Observer):
        def on_output(self, stage, msg):
            if stage == "source" and msg.index == 2:
                raise OSError("no space left on device")

    with pytest.raises(StageError, match=r"stage 'source' failed on frame 2: OSError"):
        Graph([Counter(5), Collect()], observer=Full()).run(sync=sync)


class Busy(Stage):
    """Sleeps in `process` and records how many gated stages were busy at once."""

    def __init__(self, name: str, active: list[int], peak: list[int],
                 lock: threading.Lock, gate: StageGate | None,
                 lazy: bool = False) -> None:
        self.name = name
        self.active, self.peak, self.lock = active, peak, lock
        self.gate = gate
        self.lazy = lazy

    def _work(self, msg):
        with self.lock:
            self.active[0] += 1
            self.peak[0] = max(self.peak[0], self.active[0])
        time.sleep(0.01)
        with self.lock:
            self.active[0] -= 1
        yield msg

    def process(self, msg):
        # lazy: a generator, whose work happens only when the graph pulls it.
        return self._work(msg) if self.lazy else list(self._work(msg))


@pytest.mark.parametrize("lazy", [False, True])
def test_stages_sharing_a_gate_never_process_at_once(lazy):
    def run(gate):
        active, peak, lock = [0], [0], threading.Lock()
        stages = [Busy(f"s{k}", active, peak, lock, gate, lazy) for k in range(3)]
        result = Graph([Counter(20), *stages, Collect()], queue_size=2).run()
        assert [m.value for m in result.outputs] == list(range(20))
        return peak[0], result

    peak, result = run(StageGate())
    assert peak == 1
    # The time spent waiting for the gate is input wait, not process time.
    assert all(ms < 1000 for ms in result.timings["s1"].process_ms)
    peak_free, _ = run(None)
    assert peak_free > 1   # without the gate the three do overlap (the test can fail)


class Threads(Stage):
    """Records torch's intra-op thread count in the thread that processes."""

    def __init__(self, name: str, threads: int | None, seen: dict) -> None:
        self.name, self.threads, self.seen = name, threads, seen

    def process(self, msg):
        import torch

        self.seen[self.name] = torch.get_num_threads()
        return [msg]


def test_a_stage_runs_with_its_own_torch_threads_in_threaded_mode():
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(3)
    try:
        seen: dict = {}
        stages = [Threads("one", 1, seen), Threads("two", 2, seen)]
        Graph([Counter(3), *stages, Collect()]).run()
        assert seen == {"one": 1, "two": 2}
        assert torch.get_num_threads() == 3   # the calling thread's setting is its own
        # Sync mode runs every stage in the calling thread, with its setting.
        seen.clear()
        Graph([Counter(3), *stages, Collect()]).run(sync=True)
        assert seen == {"one": 3, "two": 3}
        with pytest.raises(ValueError, match=r"stage threads .* \['bad'\]"):
            Graph([Counter(1), Threads("bad", 0, {}), Collect()])
    finally:
        torch.set_num_threads(before)


def test_a_stop_while_waiting_for_a_gate_does_not_hang():
    gate = StageGate()
    gate.acquire()  # held forever: the gated stage can never start
    active, peak, lock = [0], [0], threading.Lock()
    stages = [Boom(at=3), Busy("gated", active, peak, lock, gate)]
    t0 = time.monotonic()
    with pytest.raises(StageError, match="stage 'boom'"):
        Graph([Counter(10), *stages], queue_size=2).run()
    assert time.monotonic() - t0 < 5.0
    assert peak[0] == 0


def _has_length(items: list, n: int) -> bool:
    return len(items) == n


def _wait_until(cond, timeout_s: float = 5.0) -> None:
    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < timeout_s, "timed out"
        time.sleep(0.001)


def test_a_stage_gate_serves_the_highest_priority_waiting_first():
    gate = StageGate()
    assert gate.acquire(0)
    order: list[int] = []
    started: list[int] = []

    def worker(p: int) -> None:
        started.append(p)
        assert gate.acquire(p, timeout=10.0)
        order.append(p)
        gate.release()

    threads = []
    for p in (1, 3, 2):   # the lowest asks first
        th = threading.Thread(target=worker, args=(p,))
        th.start()
        threads.append(th)
        _wait_until(partial(_has_length, started, len(threads)))
    _wait_until(lambda: len(gate._waiting) == 3)
    gate.release()
    for th in threads:
        th.join(5.0)
    assert order == [3, 2, 1]
    assert gate.acquire(0, timeout=0.1)   # free again
    gate.release()


def test_a_stage_gate_times_out_is_cancelled_and_refuses_a_stray_release():
    gate = StageGate()
    with pytest.raises(RuntimeError, match="not held"):
        gate.release()
    assert gate.acquire(0, timeout=0.1)
    t0 = time.monotonic()
    assert not gate.acquire(1, timeout=0.1)
    assert 0.05 < time.monotonic() - t0 < 2.0
    assert not gate.acquire(1, cancelled=lambda: True)
    gate.release()
    # A claim announced for priority 2 keeps priority 1 out until 2 has taken its turn.
    assert gate.acquire(0)
    gate.release(expect=2)
    assert not gate.acquire(1, timeout=0.1)
    assert gate.acquire(2, timeout=0.1)
    gate.release()
    assert gate.acquire(1, timeout=0.1)
    gate.release()


class Ordered(Stage):
    """Sleeps in `process`; appends (stage, message index) to a shared log."""

    def __init__(self, name: str, gate: StageGate, log: list) -> None:
        self.name, self.gate, self.log = name, gate, log

    def process(self, msg):
        self.log.append((self.name, msg.index))
        time.sleep(0.005)
        return [msg]


def test_a_saturated_gated_lane_finishes_each_message_before_the_next():
    # The source is far faster than the lane: with a plain lock the first gated stage
    # would run ahead and fill the queues between the gated stages.
    gate, log = StageGate(), []
    stages = [Ordered(f"g{k}", gate, log) for k in range(3)]
    result = Graph([Counter(12), *stages, Collect()], queue_size=4).run()
    assert [m.value for m in result.outputs] == list(range(12))
    assert log == [(f"g{k}", i) for i in range(12) for k in range(3)]
    # One message between two gated stages, and at the end the sentinel behind it.
    assert result.queue_high_water["g1"] <= 2 and result.queue_high_water["g2"] <= 2


def test_a_stage_sets_its_own_input_queue_size():
    slow = Collect(delay_s=0.01)
    slow.input_queue_size = 1
    result = Graph([Counter(10), slow], queue_size=4).run()
    assert [m.value for m in result.outputs] == list(range(10))
    assert result.queue_high_water["sink"] == 1
    assert Graph([Counter(10), Collect(delay_s=0.01)], queue_size=4).run(
        ).queue_high_water["sink"] > 1   # the graph's size otherwise (the test can fail)
    bad = Collect()
    bad.input_queue_size = 0
    with pytest.raises(ValueError, match=r"input_queue_size .* \['sink'\]"):
        Graph([Counter(1), bad])
