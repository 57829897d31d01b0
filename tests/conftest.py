"""Test-wide settings: an explicit torch thread count, so results do not depend on the host."""

import os

import torch

torch.set_num_threads(int(os.environ.get("EPRECON_TEST_THREADS", "2")))
