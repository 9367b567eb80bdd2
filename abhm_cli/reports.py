"""The evaluation report (formats/reports.md): ``DIR/report.json``, ``DIR/report.md`` and the ROC
curves ``DIR/roc.png``, written together, and the lines ``abhm evaluate`` prints of it.

``evaluate.py`` computes the report's data (a JSON-able dict); everything here only presents it.
``json_default`` is the JSON form of the numpy values and paths in abhm's machine-readable outputs.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from abhm_cli import charts, render
from abhm_cli.atomic import OutputSet, atomic_open

REPORT_FILES = ("report.json", "report.md", "roc.png")
# An ROC curve per method: false positive rates, true positive rates, AUC.
Curves = dict[str, tuple[np.ndarray, np.ndarray, float]]


def report_paths(out_dir: Path) -> list[Path]:
    return [out_dir / name for name in REPORT_FILES]


def write_report(paths: list[Path], data: dict[str, Any], curves: Curves) -> None:
    """report.json, report.md and roc.png (``paths``, as ``report_paths`` names them), all or none."""
    json_path, markdown_path, roc_path = paths
    with OutputSet():
        with atomic_open(json_path) as handle:
            json.dump(data, handle, indent=2, default=json_default)
        with atomic_open(markdown_path) as handle:
            handle.write(markdown_report(data))
        render.save_image(charts.roc_image(curves), roc_path)


def json_default(value: Any) -> Any:
    """``json.dump``'s ``default`` for numpy scalars and arrays and paths."""
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def summary_lines(data: dict[str, Any]) -> list[str]:
    """What ``abhm evaluate`` prints on stderr: a line per method, then its map figures."""
    lines = []
    for r in data["results"]:
        secs = "" if r["build_seconds"] is None else f"  build {r['build_seconds']:.1f} s"
        lines.append(f"{r['method']}: AUC {r['auc']:.4f}  MNLL {r['mnll']:.4f}  ECE {r['ece']:.4f}{secs}")
    section = data.get("map")
    if section is None:
        return lines
    if "skipped" in section:
        return lines + [f"map metrics skipped: {section['skipped']}"]
    if "skipped" in section["reference"]:
        lines.append(f"no wall precision / recall: {section['reference']['skipped']}")
    for r in data["results"]:
        m = r.get("map")
        if m is None:
            continue
        parts = [f"{m['occupied_cells']} occupied cells"]
        if "wall_precision" in m:
            parts.append(f"wall precision {m['wall_precision']:.3f}  recall {m['wall_recall']:.3f}  "
                         f"area {m['area_ratio']:.2f}x")
        if "iou" in m:
            parts.append(f"IoU {m['iou']:.4f}")
        if "doors" in m:
            parts.append(f"doors passable {m['doors_passable']} of {m['doors']}")
        lines.append(f"{r['method']} map at {section['resolution']:g} m: " + "  ".join(parts))
    return lines


def markdown_report(data: dict[str, Any]) -> str:
    lines = [
        "# abhm evaluation report", "",
        f"- model: `{data['model']}`",
        f"- protocol: **{data['protocol']}**",
        f"- test points: {data['test_points']['count']} ({data['test_points']['occupied']} occupied, "
        f"{data['test_points']['free']} free)",
        f"- sampling: {json.dumps(data['sampling'])}", "",
        "| method | AUC | MNLL | ECE | build s | accuracy | Brier |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in data["results"]:
        secs = "" if r["build_seconds"] is None else f"{r['build_seconds']:.1f}"
        lines.append(f"| {r['method']} | {r['auc']:.4f} | {r['mnll']:.4f} | {r['ece']:.4f} | {secs} | "
                     f"{r['accuracy']:.4f} | {r['brier']:.4f} |")
    lines += ["", "## Methods", ""]
    for r in data["results"]:
        settings = ", ".join(f"{k} {_brief(v)}" for k, v in r.get("details", {}).items())
        lines.append(f"- {r['method']}: {settings}" if settings else f"- {r['method']}")
    baselines = data.get("baselines")
    if baselines:
        lines.append("")
        lines += [f"- {name.upper()}: {text}" for name, text in baselines["methods"].items()]
        lines.append(f"- build s: {baselines['build_seconds']}")
        if "training_points" in baselines:
            tp = baselines["training_points"]
            lines.append(f"- HM / BHM training points: {tp['count']} ({tp['occupied']} occupied), seed {tp['seed']}, "
                         f"prepared in {tp['seconds']:.1f} s")
    lines += _map_markdown(data)
    lines += ["", "## Reliability (predicted vs observed occupancy)", ""]
    for r in data["results"]:
        lines += [f"### {r['method']} (ECE {r['ece']:.4f})", "", "| bin | count | mean predicted | observed |",
                  "|---|---|---|---|"]
        for b in r["reliability"]:
            if b["count"]:
                lines.append(f"| {b['lo']:.1f}-{b['hi']:.1f} | {b['count']} | {b['mean_predicted']:.3f} | "
                             f"{b['observed_fraction']:.3f} |")
        lines.append("")
    lines += ["## Definitions", ""] + [f"- {k}: {v}" for k, v in data["metrics_definition"].items()] + [""]
    return "\n".join(lines)


def _map_markdown(data: dict[str, Any]) -> list[str]:
    section = data.get("map")
    if section is None:
        return []
    h, w = section["shape"]
    lines = ["", f"## Map geometry ({section['resolution']:g} m cells)", "",
             f"- raster: {w} x {h} cells over {section['raster']}, bounds "
             f"[{', '.join(f'{v:.3f}' for v in section['bounds'])}]"]
    if "skipped" in section:
        return lines + [f"- skipped: {section['skipped']}"]
    reference = section["reference"]
    if "skipped" in reference:
        lines.append(f"- no wall precision / recall: {reference['skipped']}")
    else:
        lines.append(f"- reference: counting grid of {reference['scans_used']} scans ({reference['scans']}), "
                     f"{reference['occupied_cells']} occupied cells; {reference['rule']}")
    truth = section.get("truth")
    if truth is not None:
        doors = (f"{truth['doors']} doors, {truth['doors_passable']} passable in the truth, "
                 f"{truth['doors_passable_observed']} on its observed cells (unobserved ones unknown)"
                 if truth["doors"] is not None else truth["doors_note"])
        lines.append(f"- ground truth: {truth['observed_cells']} observed cells "
                     f"({truth['occupied_observed_cells']} occupied); {doors}")
    columns = [("occupied_cells", "occupied cells"), ("wall_precision", "wall precision"),
               ("wall_recall", "wall recall"), ("area_ratio", "area ratio"), ("iou", "IoU"),
               ("doors_passable", "doors passable")]
    rows = [(r["method"], r["map"]) for r in data["results"] if "map" in r]
    if "skipped" not in reference and truth is not None:
        rows.append(("counting grid (reference)", {**reference, "wall_precision": None, "wall_recall": None,
                                                   "area_ratio": None}))
    shown = [(key, title) for key, title in columns if any(key in m for _, m in rows)]
    if not rows:
        return lines
    lines += ["", "| method | " + " | ".join(t for _, t in shown) + " |", "|---" * (len(shown) + 1) + "|"]
    for name, figures in rows:
        cells = []
        for key, _ in shown:
            value = figures.get(key)
            if value is None:
                cells.append("")
            elif key == "doors_passable":
                cells.append(f"{value} of {figures['doors']}")
            elif key == "occupied_cells":
                cells.append(str(value))
            elif key == "area_ratio":
                cells.append(f"{value:.2f}x")
            else:
                cells.append(f"{value:.4f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [""] + [f"- {k}: {v}" for k, v in section["definitions"].items()]
    return lines


def _brief(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list) and len(value) > 8:
        return f"[{', '.join(_brief(v) for v in value[:8])}, ...]"
    return str(value)
