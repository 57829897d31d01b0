"""`eprecon run --torch-profile`: a Chrome trace of one fragment through the model stages.

`FragmentTrace` keeps one fragment's keyframe window and the GRU state its reconstruction
read while the run goes, and afterwards re-runs that fragment through the three model
stages in the calling thread under `torch.profiler`, writing a Chrome trace
(`chrome://tracing`, Perfetto). The re-run computes exactly what the run
computed for that fragment (same inputs, same state; see `pipeline.replay`); profiling
after the graph keeps the profiler's overhead out of the run's timings and out of the
stage threads (torch's profiler records the thread that started it).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

TRACE_JSON = "trace.json"


class FragmentTrace:
    """`--torch-profile`: a Chrome trace of one fragment through the model stages.

    While the run goes, `observe` (the run's observer calls it for every stage output)
    keeps the keyframe window of fragment `fragment` (or of the latest earlier one while
    that has not come) and the GRU state its reconstruction read; `write` re-runs that
    fragment through fresh depth-prior, reconstruction and panoptic stages in this
    thread under `torch.profiler` and exports the trace. Each stage's call is one
    `record_function` range ("depth_prior fragment 1", ...).

    Args:
        fragment: which fragment (default 1, the second: the first also pays one-off
            costs such as kernel-map caches and allocator growth).
    """

    def __init__(self, fragment: int = 1) -> None:
        self.fragment = int(fragment)
        self._window: Any = None
        self._state: dict[int, Any] = {}

    def observe(self, stage: str, msg: Any) -> None:
        """Keep what `write` needs (called from the keyframe and recon stage threads:
        each touches its own attribute only)."""
        from pipeline.messages import KeyframeWindowMsg, VolumeMsg

        if stage == "keyframes" and isinstance(msg, KeyframeWindowMsg) and \
                msg.fragment <= self.fragment:
            self._window = msg
        elif stage == "recon" and isinstance(msg, VolumeMsg) and msg.fragment <= self.fragment:
            self._state = {msg.fragment: msg.payload.state_in}

    @property
    def traced_fragment(self) -> int | None:
        return None if self._window is None else int(self._window.fragment)

    def write(self, net: Any, path: str | Path, *, bf16: bool = False,
              threads: int | None = None) -> Path | None:
        """Profile the kept fragment and write its Chrome trace to `path`; None when the
        run had no fragment."""
        import torch
        from torch.profiler import ProfilerActivity, record_function
        from torch.profiler import profile as torch_profile

        # The store's package brings the ground-truth builder and scipy: kept out of
        # `import pipeline.run`, which imports this module.
        from eprecon.data.groundtruth.store import atomic_write_bytes
        from pipeline.stages.model import model_stages

        window = self._window
        if window is None:
            return None
        dp, recon, pan = model_stages(net, bf16=bf16)
        state = self._state.get(window.fragment)
        if state is not None:
            recon.state = state
        activities = [ProfilerActivity.CPU]
        if next(net.parameters()).device.type == "cuda":
            activities.append(ProfilerActivity.CUDA)
        before = torch.get_num_threads()
        if threads is not None:
            torch.set_num_threads(int(threads))
        try:
            t0 = time.perf_counter()
            with torch_profile(activities=activities) as prof:
                msgs: list[Any] = [window]
                for stage in (dp, recon, pan):
                    with record_function(f"{stage.name} fragment {window.fragment}"):
                        msgs = [o for m in msgs for o in stage.process(m)]
            elapsed_ms = (time.perf_counter() - t0) * 1000.0
        finally:
            torch.set_num_threads(before)
        path = Path(path)
        prof.export_chrome_trace(str(path))
        # A marker of what the trace is, in the trace itself (viewers ignore extra keys).
        data = json.loads(path.read_text(encoding="utf-8"))
        data["eprecon"] = {"fragment": window.fragment, "stages": ["depth_prior", "recon",
                                                                   "panoptic"],
                           "profiled_ms": round(elapsed_ms, 3), "bf16": bf16}
        text = json.dumps(data, indent=1) + "\n"
        atomic_write_bytes(path, lambda f: f.write(text.encode("utf-8")))
        return path
