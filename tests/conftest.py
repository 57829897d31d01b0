"""Test-wide settings: an explicit torch thread count, so results do not depend on the host.

One thread by default: on a loaded 2-core machine OpenMP's busy-waiting makes small
2-thread ops stall; tests that are about thread counts set them themselves.
"""

import os

import torch

torch.set_num_threads(int(os.environ.get("EPRECON_TEST_THREADS", "1")))
