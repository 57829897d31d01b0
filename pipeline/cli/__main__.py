"""`python -m pipeline.cli ...` (as `torchrun -m pipeline.cli train ...` runs it)."""

import sys

from pipeline.cli.parser import main

if __name__ == "__main__":
    sys.exit(main())
