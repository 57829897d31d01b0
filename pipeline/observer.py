"""The graph's observer for a run (`RunObserver`): what the run records beside the
stages' outputs, the poses it used, its progress bars; and `FragmentProgress`, what a
run says after each fragment."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from tqdm import tqdm

from pipeline.memory import peak_rss_mb, release_free_heap
from pipeline.messages import FrameMsg, KeyframeWindowMsg


@dataclass(frozen=True)
class FragmentProgress:
    """Where a run stands after fusing a fragment.

    Attributes:
        fragment: its index. keyframes: keyframes in fragments emitted so far.
        elapsed_s: seconds since the graph started. scene_voxels: the global scene's
        voxels after it.
    """

    fragment: int
    keyframes: int
    elapsed_s: float
    scene_voxels: int


class RunObserver:
    """The graph's observer for a run: forwards to the recorder, keeps the poses used,
    drives the progress bars. Each method is called from one stage's thread only."""

    def __init__(self, recorder: Any, progress: bool, frames_total: int | None,
                 trace: Any = None,
                 on_fragment: Callable[[FragmentProgress], None] | None = None,
                 bound_heap: bool = False) -> None:
        self.recorder = recorder
        self.bound_heap = bound_heap
        self.trace = trace
        self.on_fragment = on_fragment
        self.poses: list[tuple[int, np.ndarray]] = []
        # For the per-fragment run figures (perf/run/... on the fragment timeline).
        self.t0 = time.monotonic()
        self.keyframes = 0
        # What a person watching sees: from a fragment's window leaving the keyframe
        # stage (its last keyframe is in) to its scene update, seconds.
        self._window_out: dict[int, float] = {}
        self.update_latency_s: list[float] = []
        self.frames_bar = self.fragments_bar = None
        if progress:
            self.frames_bar = tqdm(total=frames_total, desc="frames", unit="frame",
                                   position=0, leave=True)
            self.fragments_bar = tqdm(desc="fragments", unit="fragment", position=1,
                                      leave=True)

    def on_output(self, stage: str, msg: Any) -> None:
        self.recorder.on_output(stage, msg)
        if self.trace is not None:
            self.trace.observe(stage, msg)
        if stage == "pose" and isinstance(msg, FrameMsg):
            if msg.world_from_cam is not None:
                self.poses.append((msg.index, msg.world_from_cam))
            if self.frames_bar is not None:
                self.frames_bar.update(1)
        elif stage == "keyframes" and isinstance(msg, KeyframeWindowMsg):
            self.keyframes += len(msg.frames)
            self._window_out[int(msg.fragment)] = time.monotonic()
        elif stage == "fusion":
            fragment = getattr(msg, "fragment", None)
            sent = None if fragment is None else self._window_out.pop(int(fragment), None)
            if sent is not None:
                self.update_latency_s.append(time.monotonic() - sent)
            if self.fragments_bar is not None:
                self.fragments_bar.update(1)
            if self.on_fragment is not None:
                scene = getattr(getattr(msg, "payload", None), "scene", None)
                self.on_fragment(FragmentProgress(
                    int(msg.fragment), self.keyframes, time.monotonic() - self.t0,
                    int(scene.num_voxels) if scene is not None else 0))

    def on_timing(self, stage: str, msg: Any, process_ms: float, wait_ms: float) -> None:
        self.recorder.on_timing(stage, msg, process_ms, wait_ms)

    def on_fragment_done(self, fragment: int) -> None:
        self.recorder.on_fragment_done(fragment)
        # Throughput and memory so far, beside the stage latencies under perf/.
        elapsed = time.monotonic() - self.t0
        self.recorder.log_latency("run", self.keyframes / elapsed if elapsed > 0 else 0.0,
                                  fragment=fragment, what="keyframes_per_s")
        self.recorder.log_latency("run", peak_rss_mb(), fragment=fragment, what="peak_rss_mb")
        if self.bound_heap:
            release_free_heap()

    def close(self) -> None:
        for bar in (self.frames_bar, self.fragments_bar):
            if bar is not None:
                bar.close()
