"""The paper's Table V (ablations) from trained models: one checkpoint per row, every row
scored on the same scenes by `benchmarks/quality.py`, printed in the paper's columns.

Each row is NAME=CHECKPOINT; a row whose model has a scene refiner is reconstructed
twice, with it and without it (`no_refiner`), since the refiner was trained on the classes of
the model that reads both kinds of features and may repaint another row's classes. The
paper's rows are "w/o depth prior", "panoptic from voxels", "panoptic from images" and
the full model; `eprecon train --stage panoptic --features-from voxels|images` retrains
the panoptic head for the middle two, `eprecon train --stage all --depth-prior` the
reconstruction with the prior on.

    python benchmarks/table_v.py --scenes data/test5/scene00*_00 \\
        --row "w/o depth prior=weights/eprecon_cpu.safetensors" \\
        --row "pano. from voxels=runs/voxels/final.safetensors" --out out/table_v
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

# The paper's columns, then what it does not report.
COLUMNS = (("Recall", "recall", 3), ("Prec", "precision", 3), ("F-score", "fscore", 3),
           ("mIoU", "miou", 1), ("AP50", "ap50", 3), ("AP25", "ap25", 3), ("PQ", "pq", 1))


def _slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_") or "row"


def variants_for(config) -> str:
    """`quality.py --only` for a row's `ModelConfig`: without the scene refiner too,
    where the model has one."""
    return "full,no_refiner" if config.refiner is not None else "full"


def format_rows(rows: dict[str, dict], protocol: str) -> str:
    """A markdown table of `rows` ({row name: quality.py's summary.json}) under
    `protocol`: a line per row and variant that has the protocol's figures."""
    head = "| row | refiner | " + " | ".join(c for c, _, _ in COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 2)]
    for name, summary in rows.items():
        for variant, label in (("full", "yes"), ("no_refiner", "no")):
            figures = summary.get(variant, {}).get(protocol)
            if figures is None:
                continue
            cells = []
            for _, key, digits in COLUMNS:
                v = figures.get(key)
                cells.append("-" if v is None else f"{float(v):.{digits}f}")
            lines.append(f"| {name} | {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--row", action="append", default=[], metavar="NAME=CKPT",
                        help="a row of the table and its checkpoint; repeatable, in order")
    parser.add_argument("--scenes", type=Path, nargs="+", required=True)
    parser.add_argument("--out", type=Path, default=Path("out/table_v"))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--protocols", default="seen,benchmark")
    parser.add_argument("--reuse", action="store_true",
                        help="print rows whose OUT/ROW/summary.json exists without running "
                             "them again")
    args = parser.parse_args(argv)
    rows: dict[str, Path] = {}
    for spec in args.row:
        name, sep, ckpt = spec.partition("=")
        if not sep or not name.strip() or not ckpt.strip():
            parser.error(f"--row expects NAME=CHECKPOINT, got {spec!r}")
        if not Path(ckpt).is_file():
            parser.error(f"--row {name}: {ckpt} is not a file")
        rows[name.strip()] = Path(ckpt)
    if not rows:
        parser.error("give at least one --row")

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import quality

    from eprecon.model.checkpoint import read_checkpoint

    summaries: dict[str, dict] = {}
    for name, ckpt in rows.items():
        out = args.out / _slug(name)
        if not (args.reuse and (out / "summary.json").is_file()):
            print(f"== row {name}: {ckpt}", flush=True)
            code = quality.main(["--checkpoint", str(ckpt), "--out", str(out),
                                 "--threads", str(args.threads), "--ablations",
                                 "--only", variants_for(read_checkpoint(ckpt).config),
                                 "--protocols", args.protocols,
                                 "--scenes", *map(str, args.scenes)])
            if code:
                return code
        summaries[name] = json.loads((out / "summary.json").read_text())
    for protocol in [p.strip() for p in args.protocols.split(",") if p.strip()]:
        print(f"\nTable V, {len(args.scenes)} scenes, protocol {protocol}")
        print(format_rows(summaries, protocol))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
