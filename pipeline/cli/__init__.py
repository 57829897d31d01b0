"""The `eprecon` command line: one parser (`pipeline.cli.parser`), one subcommand per user
job, their handlers in a module per group (`reconstruct`: demo, run; `info`: info, config;
`data`: make-data, make-gt; `evaluate`: eval; `train`; `recordings`: replay, diff,
profile). `python -m pipeline.cli` runs `main` too.

Nothing here runs at import time, and heavy imports (torch, the model) happen inside each
subcommand's run function so that `--help` is fast.
"""

from pipeline.cli.args import UserError
from pipeline.cli.parser import build_parser, main

__all__ = ["UserError", "build_parser", "main"]
