"""Frames from datasets and videos, the synthetic scene generator, and ground truth."""
