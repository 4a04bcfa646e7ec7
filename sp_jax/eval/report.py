"""Paper-style tables (text) and a markdown report with PNG figures, drawn with PIL only.

Figures: per category, a few queries with the predicted points on the image (green = correct, red = wrong), the
target drawn beside them (touchable: the mask as a blue overlay; air: the ground-truth answer's points as blue
crosses and the anchor centres as yellow squares); and error histograms (air |r - r*|, touchable |Z - Z_ref|).
"""

from __future__ import annotations

import json
import textwrap
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from sp_jax import geometry, points
from sp_jax.eval import bench as bench_lib
from sp_jax.eval.metrics import QueryResult, Scores

_GREEN, _RED, _BLUE, _YELLOW = (40, 200, 60), (230, 40, 40), (40, 110, 255), (255, 220, 0)


def _fmt(x: float | None, digits: int = 4) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def format_tables(metrics: dict[str, Any]) -> str:
    """Markdown tables in the paper's layout (Table 2: touchable; Tables 3-4: air overall and by category)."""
    parts = []
    if "touchable" in metrics:
        t = metrics["touchable"]
        cats = list(t["by_category"])
        mae = t["mae_z_mm"]
        parts.append("### Touchable points (Acc2D; MAE_Z in mm)\n")
        parts.append(
            _table(
                ["Overall", *cats, "MAE_Z(in)", "MAE_Z(out)", "MAE_Z(all)"],
                [
                    [_fmt(t["overall"]), *(_fmt(t["by_category"][c]) for c in cats)]
                    + [_fmt(mae[k], 1) for k in ("in", "out", "all")]
                ],
            )
        )
        parts.append(
            f"\n{t['n_queries']} queries, {t['n_points']} points; {t['n_no_point']} queries without a point, "
            f"{t['n_no_z']} points without Z, {t['n_z_out_of_range']} with Z out of range, "
            f"{t['n_depth_invalid']} points on invalid reference depth."
        )
    if "air" in metrics:
        a = metrics["air"]
        keys = ("DirPt", "MetPt@5cm", "FullPt")
        parts.append("\n### Air points (micro over points)\n")
        parts.append(_table([*keys, "MeanErr (cm)"], [[*(_fmt(a[k]) for k in keys), _fmt(a["MeanErr_cm"])]]))
        rows = [
            [c, *(_fmt(b[k]) for k in keys), _fmt(b["MeanErr_cm"]), str(b["n_points"])]
            for c, b in a["by_category"].items()
        ]
        parts.append("\n" + _table(["Category", *keys, "MeanErr (cm)", "points"], rows))
        parts.append(f"\n{a['n_queries']} queries, {a['n_points']} counted points; {a['n_no_point']} without a point.")
    missing = metrics.get("missing", {"n": 0})
    if missing["n"]:
        shown = ", ".join(missing["ids"][:10]) + (" ..." if missing["n"] > 10 else "")
        parts.append(f"\n**{missing['n']} queries have no prediction** (scored as wrong): {shown}")
    return "\n".join(parts) + "\n"


# ----------------------------------------------------------------------------------------------------------------------
# Figures.


def _pixel_of(uv: tuple[int, int], size: tuple[int, int]) -> tuple[float, float]:
    x, y = points.from_uv(uv[0], uv[1], *size)
    return float(x), float(y)


def _mark(
    draw: ImageDraw.ImageDraw, xy: tuple[float, float], color: tuple[int, int, int], r: float, shape: str
) -> None:
    x, y = xy
    if shape == "cross":
        draw.line([(x - r, y - r), (x + r, y + r)], fill=color, width=2)
        draw.line([(x - r, y + r), (x + r, y - r)], fill=color, width=2)
    elif shape == "square":
        draw.rectangle([x - r, y - r, x + r, y + r], outline=color, width=2)
    else:
        draw.ellipse([x - r, y - r, x + r, y + r], outline=color, width=2)


# Drawn queries are upscaled to at least this many pixels on the longer side so points and labels stay legible.
MIN_FIGURE_SIDE = 384


def draw_query(result: QueryResult, path: str | Path) -> None:
    """The query's image (upscaled to >= `MIN_FIGURE_SIDE` px) with its target and predicted points (see the module
    docstring for the colours and markers) and the instruction as a caption below."""
    q = result.query
    image = Image.fromarray(bench_lib.load_image(q))
    if q.kind == "touchable":
        overlay = np.asarray(image, dtype=np.float32)
        mask = bench_lib.load_mask(q)
        overlay[mask] = 0.55 * overlay[mask] + 0.45 * np.array(_BLUE, np.float32)
        image = Image.fromarray(overlay.astype(np.uint8))
    scale = max(1.0, MIN_FIGURE_SIDE / max(q.image_size))
    image = image.resize((round(image.width * scale), round(image.height * scale)), Image.Resampling.NEAREST)
    r = max(5.0, 0.015 * max(image.size))

    def at(uv: tuple[int, int]) -> tuple[float, float]:
        x, y = _pixel_of(uv, q.image_size)
        return (x + 0.5) * scale - 0.5, (y + 0.5) * scale - 0.5

    draw = ImageDraw.Draw(image)
    if q.kind == "air":
        centers = np.stack([q.objects[i].box.center for i in q.anchors])
        front = centers[:, 2] > 0
        for xy in geometry.project(centers[front], q.intrinsics):
            _mark(draw, ((float(xy[0]) + 0.5) * scale - 0.5, (float(xy[1]) + 0.5) * scale - 0.5), _YELLOW, r, "square")
        for u, v, _ in points.parse(q.answer or "").points:
            _mark(draw, at((u, v)), _BLUE, r, "cross")
    for p in result.points:
        u, v = p.uvz[0], p.uvz[1]
        if 0 <= u < points.UV_RANGE and 0 <= v < points.UV_RANGE:  # out-of-range predictions cannot be drawn
            _mark(draw, at((u, v)), _GREEN if p.correct else _RED, r, "circle")
    font = ImageFont.load_default(size=14)
    label = f"{q.id} [{q.subtype or q.category}] score {result.score:.2f}"
    draw.rectangle(draw.textbbox((4, 4), label, font=font), fill=(0, 0, 0))  # readable on any image
    draw.text((4, 4), label, fill=(255, 255, 255), font=font)
    caption = textwrap.wrap(q.question, width=max(20, image.width // 8))
    line = font.size + 4
    framed = Image.new("RGB", (image.width, image.height + line * len(caption) + 8), (255, 255, 255))
    framed.paste(image, (0, 0))
    text = ImageDraw.Draw(framed)
    for i, part in enumerate(caption):
        text.text((4, image.height + 4 + i * line), part, fill=(0, 0, 0), font=font)
    framed.save(path)


def histogram_png(values: Sequence[float], path: str | Path, title: str, bins: int = 20, size=(480, 300)) -> None:
    """A bar histogram of `values` with the title, the range and the count."""
    w, h = size
    image = Image.new("RGB", size, (255, 255, 255))
    draw = ImageDraw.Draw(image)
    values = np.asarray(values, dtype=np.float64)
    lo, hi = (float(values.min()), float(values.max())) if values.size else (0.0, 1.0)
    counts, edges = np.histogram(values, bins=bins, range=(lo, hi if hi > lo else lo + 1.0))
    left, right, top, bottom = 40, w - 10, 30, h - 30
    peak = max(int(counts.max(initial=0)), 1)
    bar = (right - left) / bins
    for i, c in enumerate(counts):
        y = bottom - (bottom - top) * c / peak
        draw.rectangle([left + i * bar + 1, y, left + (i + 1) * bar - 1, bottom], fill=_BLUE)
    draw.line([(left, bottom), (right, bottom)], fill=(0, 0, 0))
    draw.line([(left, top), (left, bottom)], fill=(0, 0, 0))
    draw.text((left, 8), f"{title}  (n={values.size})", fill=(0, 0, 0))
    draw.text((left, bottom + 6), f"{edges[0]:.3g}", fill=(0, 0, 0))
    draw.text((right - 40, bottom + 6), f"{edges[-1]:.3g}", fill=(0, 0, 0))
    draw.text((4, top), str(peak), fill=(0, 0, 0))
    image.save(path)


def _examples(results: Sequence[QueryResult], per_category: int) -> dict[str, list[QueryResult]]:
    groups: dict[str, list[QueryResult]] = {}
    for r in results:
        key = f"{r.query.kind}-{r.query.category}"
        if len(groups.setdefault(key, [])) < per_category:
            groups[key].append(r)
    return groups


def write_report(scores: Scores, out_dir: str | Path, per_category: int = 3) -> Path:
    """Writes `report.md`, `metrics.json` and the PNG figures under `out_dir`; returns the report's path."""
    out = Path(out_dir)
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(scores.metrics, indent=2) + "\n")
    lines = ["# Evaluation report\n", format_tables(scores.metrics)]
    air_err = [100 * p.dist_err_m for r in scores.results for p in r.points if p.correct and p.dist_err_m is not None]
    z_err = [p.z_err_mm for r in scores.results for p in r.points if p.z_err_mm is not None]
    hists = [
        ("air_distance_error.png", air_err, "air |r - r*| (cm), relation-correct metric points"),
        ("touchable_depth_error.png", z_err, "touchable |Z - Z_ref| (mm)"),
    ]
    lines.append("\n## Error histograms\n")
    for name, values, title in hists:
        if values:
            histogram_png(values, fig_dir / name, title)
            lines.append(f"![{title}](figures/{name})\n")
    lines.append("\n## Examples (green: correct prediction, red: wrong; blue: target; yellow: anchors)\n")
    for key, group in _examples(scores.results, per_category).items():
        lines.append(f"\n### {key}\n")
        for r in group:
            name = f"{key}-{r.query.id}.png".replace("/", "_")
            draw_query(r, fig_dir / name)
            text = "(no prediction)" if r.text is None else r.text.replace("\n", " ")[:200]
            lines.append(f"- `{r.query.id}` score {r.score:.2f}: {r.query.question[:160]}  \n  answer: `{text}`\n")
            lines.append(f"  ![{r.query.id}](figures/{name})\n")
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
