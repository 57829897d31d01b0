"""The EPRecon network: backbone, depth prior, coarse-to-fine reconstruction, panoptic head."""
