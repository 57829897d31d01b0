"""Plain-text tables of evaluation results (what `eprecon eval` prints)."""

from __future__ import annotations

import math
from collections.abc import Sequence

from eprecon.data.labels import SCANNET20_NAMES

# (key, header, format) of the main table's columns.
COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("acc_cm", "Acc", "{:.2f}"), ("comp_cm", "Comp", "{:.2f}"),
    ("precision", "Prec", "{:.3f}"), ("recall", "Rec", "{:.3f}"), ("fscore", "F", "{:.3f}"),
    ("abs_rel", "AbsRel", "{:.3f}"), ("rmse", "RMSE", "{:.3f}"),
    ("delta_1_25", "d<1.25", "{:.3f}"), ("miou", "mIoU", "{:.1f}"),
    ("ap", "AP", "{:.3f}"), ("ap50", "AP50", "{:.3f}"), ("ap25", "AP25", "{:.3f}"),
    ("pq", "PQ", "{:.1f}"), ("sq", "SQ", "{:.1f}"), ("rq", "RQ", "{:.1f}"),
    ("pq_things", "PQth", "{:.1f}"), ("pq_stuff", "PQst", "{:.1f}"),
)
UNITS = ("Acc, Comp: cm; RMSE: m; Prec, Rec, F, AbsRel, d<1.25, AP: fractions; "
         "mIoU, PQ, SQ, RQ: percent; '-': undefined (no such class in the ground truth)")


def _fmt(value: object, fmt: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    if isinstance(value, float) and math.isinf(value):
        return "inf"
    return fmt.format(value)


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h)
              for i, h in enumerate(header)]
    def line(cells: Sequence[str]) -> str:
        first = cells[0].ljust(widths[0])
        rest = [c.rjust(w) for c, w in zip(cells[1:], widths[1:])]
        return "  ".join([first, *rest]).rstrip()
    out = [line(header), line(["-" * w for w in widths])]
    out += [line(r) for r in rows]
    return "\n".join(out)


def format_table(rows: Sequence[dict], summary: dict | None = None) -> str:
    """One line per scene row (and the summary, when there are several scenes)."""
    header = ["scene", *(h for _, h, _ in COLUMNS)]
    body = [[str(r.get("scene", "?")), *(_fmt(r.get(k), f) for k, _, f in COLUMNS)]
            for r in rows]
    if summary is not None and len(rows) > 1:
        body.append([f"mean ({len(rows)})", *(_fmt(summary.get(k), f)
                                              for k, _, f in COLUMNS)])
    text = _table(header, body) + "\n" + UNITS
    if len(rows) > 1:
        text += ("\nmean: geometry and depth averaged over scenes; mIoU, AP and PQ pooled "
                 "over scenes")
    return text


def format_class_table(result: dict) -> str:
    """Per-class IoU, AP, AP50, AP25, PQ, SQ, RQ of a row or summary, for the classes
    that have ground truth or predictions."""
    iou = result.get("iou_per_class", {})
    ap = result.get("ap_per_class", {})
    pq = result.get("pq_per_class", {})
    header = ["class", "IoU", "AP", "AP50", "AP25", "PQ", "SQ", "RQ", "TP", "FP", "FN"]
    body = []
    for name in SCANNET20_NAMES:
        i = iou.get(name)
        a = ap.get(name, {})
        p = pq.get(name, {})
        counts = (p.get("tp", 0) or 0) + (p.get("fp", 0) or 0) + (p.get("fn", 0) or 0)
        if _fmt(i, "{}") == "-" and _fmt(a.get("ap50"), "{}") == "-" and counts == 0:
            continue
        body.append([name, _fmt(i, "{:.1f}"), _fmt(a.get("ap"), "{:.3f}"),
                     _fmt(a.get("ap50"), "{:.3f}"), _fmt(a.get("ap25"), "{:.3f}"),
                     _fmt(p.get("pq"), "{:.1f}"), _fmt(p.get("sq"), "{:.1f}"),
                     _fmt(p.get("rq"), "{:.1f}"), str(p.get("tp", 0)), str(p.get("fp", 0)),
                     str(p.get("fn", 0))])
    return _table(header, body)
