"""The streaming runtime and the `eprecon` command line; calls into `eprecon`."""
