"""How exactly the golden recording replays on this machine.

Dense convolutions (oneDNN) pick their kernels by the CPU's vector instructions, so the
golden replays bit for bit on the kind of CPU it was recorded on (its summary's
`cpu_kernels`) and within 1e-4 elsewhere (`pipeline.replay.replayer`).
"""

from __future__ import annotations

from eprecon.machine import cpu_kernels
from pipeline.replay import GOLDEN_RECORDING, Tolerance, golden_dir
from pipeline.replay.recording import run_facts

RECORDED_CPU = run_facts(golden_dir() / GOLDEN_RECORDING).cpu_kernels
SAME_CPU = RECORDED_CPU == cpu_kernels()
GOLDEN_ATOL = 0.0 if SAME_CPU else 1e-4
# `--atol` for the CLI, and the tolerance for `replay()`.
ATOL_ARGS = [] if SAME_CPU else ["--atol", str(GOLDEN_ATOL)]
GOLDEN_TOLERANCE = Tolerance(atol=GOLDEN_ATOL)
