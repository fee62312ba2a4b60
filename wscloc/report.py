"""The evaluation report: tables and figures from `wscloc eval`, as report.md (with PNG files
beside it) and a self-contained report.html (figures embedded as base64 PNG data URIs, inline
CSS, no scripts, so it opens offline anywhere).

Figures are drawn with matplotlib's object-oriented API on the Agg canvas (no pyplot, no
global backend switch, no display needed).  This module knows nothing about torch or the
radiance field: `wscloc.report_data` renders what the report shows and hands it over in a
:class:`ReportData`.
"""

from __future__ import annotations

import base64
import html
import io
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

from . import __version__
from .io import atomic_write_bytes, atomic_write_text

# one colour per pose model, in order (main model first); label kinds have their own
MODEL_COLOURS = ["#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf"]
LABEL_STYLE = {
    "ground truth": dict(color="black", marker="o", s=14, zorder=3),
    "initial": dict(color="#ff7f0e", marker="x", s=26, zorder=4),
    "refined": dict(color="#1f77b4", marker="+", s=40, zorder=5),
}


@dataclass
class Panel:
    label: str
    image: np.ndarray  # (H, W, 3) uint8 or float in [0, 1]; or (H, W) depth with NaN holes
    kind: str = "rgb"  # rgb | depth


@dataclass
class RenderRow:
    title: str
    panels: list[Panel]


@dataclass
class SyntheticView:
    source: str  # source training frame
    source_image: np.ndarray
    image: np.ndarray
    caption: str = ""


@dataclass
class ReportData:
    """Everything the report shows.  Positions are (N, 3) in ``frame`` ("ground truth" after
    each label set's Sim(3), or "label frame" when there is no ground truth)."""

    metrics: dict
    frame: str = "ground truth"
    train_positions: dict = field(default_factory=dict)  # kind -> ((N, 3), sequences (N,))
    test_gt: tuple | None = None  # ((M, 3), sequences (M,))
    test_predictions: dict = field(default_factory=dict)  # model title -> (M, 3), test_gt order
    model_titles: dict = field(default_factory=dict)  # model dir -> title
    render_rows: list = field(default_factory=list)  # RenderRow
    synthetic: list = field(default_factory=list)  # SyntheticView
    synthetic_source: str = ""


# -- figures ---------------------------------------------------------------------------------------


def _figure(w: float, h: float):
    fig = Figure(figsize=(w, h), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight", facecolor="white")
    return buf.getvalue()


def plane_axes(points: np.ndarray) -> tuple[int, int]:
    """The two world axes along which ``points`` (N, 3) extend most (the top-down view)."""
    ext = np.ptp(points, axis=0) if len(points) else np.ones(3)
    a, b = sorted(np.argsort(-ext)[:2].tolist())
    return a, b


def _by_sequence(xy: np.ndarray, seqs):
    seqs = list(seqs)
    for s in dict.fromkeys(seqs):
        idx = [i for i, q in enumerate(seqs) if q == s]
        yield s, xy[idx]


def plot_trajectories(d: ReportData) -> bytes | None:
    """Top-down camera positions: training labels (ground truth / initial / refined) and test
    predictions vs ground truth."""
    everything = [p for p, _ in d.train_positions.values()] + ([d.test_gt[0]] if d.test_gt else []) \
        + list(d.test_predictions.values())
    if not everything:
        return None
    ref = d.train_positions.get("ground truth", (None,))[0]
    base = np.concatenate([ref, d.test_gt[0]]) if ref is not None and d.test_gt else np.concatenate(everything)
    a, b = plane_axes(base)
    names = "xyz"
    panels = int(bool(d.train_positions)) + int(bool(d.test_predictions))
    fig = _figure(6.2 * panels, 5.4)
    k = 0
    unit = "m" if d.frame == "ground truth" else "label units"
    if d.train_positions:
        k += 1
        ax = fig.add_subplot(1, panels, k)
        gt = d.train_positions.get("ground truth")
        if gt is not None:
            for _, xy in _by_sequence(gt[0], gt[1]):
                ax.plot(xy[:, a], xy[:, b], "-", color="0.75", lw=1, zorder=1)
        for kind, (pos, seqs) in d.train_positions.items():
            st = LABEL_STYLE.get(kind, dict(marker=".", s=14))
            ax.scatter(pos[:, a], pos[:, b], label=kind if kind == "ground truth" else f"{kind} labels", **st)
        ax.set_title(f"training cameras ({'aligned to ground truth' if gt is not None else 'label frame'})")
        _finish_axes(ax, names[a], names[b], unit)
    if d.test_predictions:
        k += 1
        ax = fig.add_subplot(1, panels, k)
        if d.test_gt:
            gt_xy, gt_seq = d.test_gt
            for _, xy in _by_sequence(gt_xy, gt_seq):
                ax.plot(xy[:, a], xy[:, b], "-", color="0.75", lw=1, zorder=1)
            ax.scatter(gt_xy[:, a], gt_xy[:, b], label="ground truth", **LABEL_STYLE["ground truth"])
        for j, (title, pos) in enumerate(d.test_predictions.items()):
            c = MODEL_COLOURS[j % len(MODEL_COLOURS)]
            if d.test_gt:  # error segments of every model, faint

                seg = np.stack([d.test_gt[0][:, [a, b]], pos[:, [a, b]]], 1)
                ax.add_collection(LineCollection(seg, colors=c, linewidths=0.6, alpha=0.45, zorder=2))
            ax.scatter(pos[:, a], pos[:, b], color=c, marker="^" if j == 0 else "v", s=18, label=title, zorder=4 - j * 0.01)
        ax.set_title("test split: predictions" + (" vs ground truth" if d.test_gt else " (label frame)"))
        _finish_axes(ax, names[a], names[b], unit)
    fig.tight_layout()
    return _png(fig)


def _finish_axes(ax, xa: str, ya: str, unit: str) -> None:
    ax.set_xlabel(f"{xa} ({unit})")
    ax.set_ylabel(f"{ya} ({unit})")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, color="0.92")
    ax.legend(fontsize=7, loc="best", framealpha=0.85)


def plot_cdf(d: ReportData) -> bytes | None:
    """Cumulative distributions of test translation and rotation errors, one curve per model."""
    models = [(name, m) for name, m in d.metrics.get("models", {}).items() if m.get("per_frame")]
    if not models:
        return None
    fig = _figure(11, 3.9)
    thresholds = d.metrics.get("thresholds", [])
    for k, (key, xlabel, th_idx) in enumerate((("translation", "translation error (m)", 0),
                                               ("rotation_deg", "rotation error (deg)", 1))):
        ax = fig.add_subplot(1, 2, k + 1)
        hi = 0.0
        for j, (name, m) in enumerate(models):
            e = np.sort(np.array([p[key] for p in m["per_frame"]], dtype=np.float64))
            y = np.arange(1, len(e) + 1) / len(e)
            ax.step(np.concatenate([[0], e]), np.concatenate([[0], y]), where="post",
                    color=MODEL_COLOURS[j % len(MODEL_COLOURS)], lw=1.8, label=f"{m['title']} [{name}]")
            hi = max(hi, float(np.percentile(e, 95)) if len(e) else 0.0)
        for t in sorted({float(t[th_idx]) for t in thresholds}):
            if t <= 1.15 * hi:
                ax.axvline(t, color="0.6", lw=0.8, ls=":")
        ax.set_xlim(0, 1.15 * hi if hi > 0 else 1)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("fraction of test frames")
        ax.grid(True, color="0.92")
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    return _png(fig)


def plot_confidence(d: ReportData) -> bytes | None:
    """Error of each test frame's refined pose against its calibrated confidence, per refined model."""
    rows = [(r["title"], r["per_frame"], r.get("min_probability", 0.5))
            for r in (d.metrics.get("refinement") or {}).values() if r.get("per_frame")]
    if not rows:
        return None
    fig = _figure(11, 3.9)
    for k, (key, ylabel) in enumerate((("refined_translation", "translation error (m)"),
                                       ("refined_rotation_deg", "rotation error (deg)"))):
        ax = fig.add_subplot(1, 2, k + 1)
        for j, (title, frames, cut) in enumerate(rows):
            p = np.array([f["probability"] for f in frames])
            e = np.array([f[key] for f in frames], dtype=np.float64)
            ax.scatter(p, np.maximum(e, 1e-4), s=10, color=MODEL_COLOURS[j % len(MODEL_COLOURS)], label=title, alpha=0.7)
            ax.axvline(cut, color="0.6", lw=0.8, ls=":")
        ax.set_yscale("log")
        ax.set_xlim(-0.02, 1.02)
        ax.set_xlabel("confidence (calibrated probability of < 0.25 m / 2 deg)")
        ax.set_ylabel(ylabel)
        ax.grid(True, color="0.92")
        ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    return _png(fig)


def _as_rgb(image: np.ndarray) -> np.ndarray:
    im = np.asarray(image)
    return im if im.dtype == np.uint8 else np.clip(im, 0, 1)


def plot_render_rows(rows: list[RenderRow], title: str) -> bytes | None:
    """Rows of panels: real frames beside WFT-NeRF renders and depth maps."""
    if not rows:
        return None

    cols = max(len(r.panels) for r in rows)
    h0, w0 = rows[0].panels[0].image.shape[:2]
    cell = 2.6
    fig = _figure(cell * cols, len(rows) * (cell * h0 / w0 + 0.55))
    cmap = colormaps["turbo"].with_extremes(bad="black")
    for i, row in enumerate(rows):
        for j, p in enumerate(row.panels):
            ax = fig.add_subplot(len(rows), cols, i * cols + j + 1)
            if p.kind == "depth":
                dep = np.asarray(p.image, dtype=np.float64)
                ok = np.isfinite(dep)
                lo, hi = (np.percentile(dep[ok], [2, 98]) if ok.any() else (0.0, 1.0))
                im = ax.imshow(np.ma.masked_invalid(dep), cmap=cmap, vmin=lo, vmax=max(hi, lo + 1e-9),
                               interpolation="nearest")
                cb = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
                cb.ax.tick_params(labelsize=6)
            else:
                ax.imshow(_as_rgb(p.image), interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(p.label, fontsize=7)
            if j == 0:
                ax.set_ylabel(row.title.split(" ", 2)[-1], fontsize=6)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return _png(fig)


def plot_synthetic(views: list[SyntheticView]) -> bytes | None:
    """Source frames (top) and the synthetic views rendered around them (bottom)."""
    if not views:
        return None
    n = len(views)
    h0, w0 = views[0].image.shape[:2]
    cell = 2.4
    fig = _figure(cell * n, 2 * (cell * h0 / w0 + 0.55))
    for j, v in enumerate(views):
        ax = fig.add_subplot(2, n, j + 1)
        ax.imshow(_as_rgb(v.source_image), interpolation="nearest")
        ax.set_title(f"source {v.source}", fontsize=6)
        ax.axis("off")
        ax = fig.add_subplot(2, n, n + j + 1)
        ax.imshow(_as_rgb(v.image), interpolation="nearest")
        ax.set_title(v.caption or "synthetic view", fontsize=6)
        ax.axis("off")
    fig.tight_layout()
    return _png(fig)


# -- tables ----------------------------------------------------------------------------------------


def _f(v, fmt: str = ".3g", suffix: str = "") -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    return f"{v:{fmt}}{suffix}"


def _yes(v) -> str:
    return "yes" if v else "no"


def _coverage_note(cov: dict | None, u: str = "m") -> str:
    if not cov:
        return ""
    return (f" Test views are a median {cov['nearest_m']:.3g} {u} / {cov['nearest_deg']:.3g}° from the nearest kept "
            f"training frame; the best kept pose as the answer scores {cov['retrieval_m']:.3g} {u} / "
            f"{cov['retrieval_deg']:.3g}° (ground truth).")


def _unit(m: dict) -> str:
    """The unit of translation errors: metres, or the dense-SfM reference's own units."""
    return "ref. units" if m.get("reference") else "m"


def tables(m: dict) -> list[tuple[str, list[str], list[list[str]], str]]:
    """(heading, header, rows, footnote) of every table in the report."""
    out = []
    models = m.get("models", {})
    th = m.get("thresholds", [])
    u = _unit(m)
    if any(v.get("errors") for v in models.values()):
        head = ["model", "dir", f"median t ({u})", "median r (deg)", f"mean t ({u})", "mean r (deg)"] + \
               [f"< {t:g} {u}, {r:g}°" for t, r in th]
        rows = []
        for name, v in models.items():
            e = v.get("errors") or {}
            fr = [(_f(100 * t["fraction"], ".0f", " %") if t.get("fraction") is not None else "-")
                  for t in v.get("thresholds", [])] or ["-"] * len(th)
            rows.append([v["title"] + (" (main)" if name == m.get("main") else ""), name, _f(e.get("trans_median"), ".4g"),
                         _f(e.get("rot_median_deg"), ".3g"), _f(e.get("trans_mean"), ".4g"), _f(e.get("rot_mean_deg"), ".3g")] + fr)
        truth = "the dense-SfM reference" if m.get("reference") else "ground truth"
        out.append(("Test split: pose errors", head, rows,
                    f"{m.get('test_frames_with_gt')} of {m.get('test_frames')} test frames with {truth}. Translation "
                    f"in {truth} units" + ("" if m.get("reference") else " (metres for 7-Scenes, Cambridge and the "
                                           "built-in scene)") + ". Each model's label "
                    f"frame is mapped to {truth} by one Sim(3) fitted to its training labels only. Threshold "
                    f"columns: fraction of test frames under both limits." + _coverage_note(m.get("test_coverage"), u)))
    out += _refinement_tables(m)
    lab = m.get("labels", {})
    if lab.get("initial") or lab.get("refined"):
        rows = []
        for kind in ("initial", "refined"):
            q = lab.get(kind)
            if not q:
                continue
            e = q.get("errors") or {}
            src = f"initial ({lab.get('init')})" if kind == "initial" and lab.get("init") else kind
            rows.append([src, f"{q.get('labelled')}/{q.get('frames')}", _f(e.get("trans_median"), ".4g"),
                         _f(e.get("trans_mean"), ".4g"), _f(e.get("rot_median_deg"), ".3g"),
                         _f(e.get("rot_mean_deg"), ".3g"), _f((q.get("alignment") or {}).get("scale"), ".4g")])
        truth = "the dense-SfM reference" if m.get("reference") else "ground truth"
        note = f"Labels of the kept training frames after one Sim(3) alignment to {truth} (fitted on registered / given frames)."
        notes = [q.get("note") for q in (lab.get("initial"), lab.get("refined")) if q and q.get("note")]
        if notes:
            note += " Note: " + notes[0]
        out.append(("Label quality before and after WFT-NeRF", ["labels", "frames", f"median t ({u})", f"mean t ({u})",
                                                               "median r (deg)", "mean r (deg)", "Sim(3) scale"], rows, note))
    p = m.get("psnr") or {}
    if p:
        rows = []
        tv = p.get("train_views") or {}
        if tv:
            rows.append(["training views (refined poses, own codes, with transient)", _f(tv.get("psnr_mean"), ".2f", " dB"),
                         str(tv.get("views", "-"))])
            rows.append(["training views, static scene only", _f(tv.get("psnr_static_mean"), ".2f", " dB"), str(tv.get("views", "-"))])
        te = p.get("test_views") or {}
        if te:
            rows.append(["test views (ground-truth poses, histogram appearance)", _f(te.get("psnr_mean"), ".2f", " dB"),
                         str(te.get("views", "-"))])
            if te.get("psnr_optimised_mean") is not None:
                rows.append(["test views after test-time pose optimisation", _f(te.get("psnr_optimised_mean"), ".2f", " dB"),
                             str(te.get("views", "-"))])
        out.append(("WFT-NeRF view synthesis", ["views", "PSNR", "count"], rows,
                    (p.get("source") or "") + (f"; {p['nerf_steps']} training steps" if p.get("nerf_steps") else "")))
    rows = []
    for name, v in models.items():
        rows.append([v["title"], name, str(v.get("model")), str(v.get("backbone") or "default"), str(v.get("weights") or "-"),
                     v.get("labels", "?"),
                     _yes(v.get("rvs")), _yes(v.get("interframe")), str(v.get("steps")),
                     "x".join(map(str, v.get("input_size") or [])) or "-", str(v.get("train_frames")),
                     str(v.get("synthetic_views") if v.get("synthetic_views") is not None else "-"),
                     _f(v.get("train_seconds"), ".0f", " s")])
    out.append(("Pose models", ["model", "dir", "regressor", "backbone", "initial weights", "labels", "RVS", "IF", "steps", "input",
                                "train frames", "synthetic views", "train time"], rows,
                "RVS: TE-based random view synthesis; IF: inter-frame geometric loss. "
                "The baseline is the regressor on the initial labels without either."))
    return out


RECALLS = ((0.05, 5.0), (0.25, 2.0), (0.5, 5.0))


def _recall(per_frame: list[dict], t: float, r: float, key: str = "") -> float | None:
    if not per_frame:
        return None
    tk, rk = (f"{key}translation", f"{key}rotation_deg")
    return float(np.mean([(f[tk] < t) and (f[rk] < r) for f in per_frame]))


def _refinement_tables(m: dict) -> list:
    """Test errors with refinement, the recalls, and how the confidence separates good from bad."""
    ref = {k: v for k, v in (m.get("refinement") or {}).items() if v.get("errors")}
    if not ref:
        return []
    u = _unit(m)
    head = ["model", f"median t ({u})", "median r (deg)"] + [f"recall {t:g} {u}, {r:g}°" for t, r in RECALLS] + \
        ["refined", f"> 0.5 {u} flagged"]
    rows = []
    for name, v in [*((n, x) for n, x in m.get("models", {}).items() if n in ref), *ref.items()]:
        e, pf = v["errors"], v.get("per_frame", [])
        c = v.get("confidence") or {}
        flagged = _f(100 * c["far_flagged"], ".0f", " %") + f" of {c['far_frames']}" if c.get("far_flagged") is not None else "-"
        rows.append([v["title"], _f(e.get("trans_median"), ".4g"), _f(e.get("rot_median_deg"), ".3g")]
                    + [_f(None if _recall(pf, t, r) is None else 100 * _recall(pf, t, r), ".0f", " %") for t, r in RECALLS]
                    + ([f"{v['refined']} of {v['frames']}", flagged] if "refined" in v else ["-", "-"]))
    out = [("Test-time refinement", head, rows,
            "Each prediction placed against the radiance field (render, SIFT match, PnP) from the regressor's pose "
            "and the kept frames most like the image; below the calibrated confidence threshold the answer falls "
            "back to the regressor's pose, as it does when the evidence is weaker than nearly all of the "
            "calibration's right placements on two or more measures. Flagged: share of the frames whose refined pose "
            "is more than 0.5 off that fell back.")]
    bins_head = ["model", "confidence", "frames", f"median t ({u})", "median r (deg)"]
    bins = [[v["title"], f"{b['probability'][0]:g}-{b['probability'][1]:g}", str(b["frames"]),
             _f(b["trans_median"], ".3g"), _f(b["rot_median_deg"], ".3g")]
            for v in ref.values() for b in (v.get("confidence") or {}).get("bins", [])]
    out.append(("Refinement: error against confidence", bins_head, bins,
                "Median error of the refined pose of the test frames in each confidence bin."))
    return out


def _md_table(head, rows) -> str:
    esc = lambda s: str(s).replace("|", "\\|")  # noqa: E731
    lines = ["| " + " | ".join(map(esc, head)) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(map(esc, r)) + " |" for r in rows]
    return "\n".join(lines)


def _html_table(head, rows) -> str:
    e = html.escape
    th = "".join(f"<th>{e(str(h))}</th>" for h in head)
    body = "".join("<tr>" + "".join(f"<td>{e(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>"


def comparison(m: dict) -> str | None:
    """Plain sentences on which model did better on this run (median translation error): each
    WSCLoc model against the baseline of the same regressor, else the best one (metrics.json's
    "best"); None when nothing was measured."""
    models, best = m.get("models", {}), m.get("best")
    if best is None:
        return None
    measured = {name: v for name, v in models.items() if v.get("errors")}
    out = []
    for wn, w in measured.items():
        base = [(bn, b) for bn, b in measured.items() if b.get("kind") == "baseline" and b.get("model") == w.get("model")]
        if w.get("kind") != "wscloc" or not base:
            continue
        bn, b = base[0]
        ew, eb = w["errors"], b["errors"]
        pair = (f"{eb['trans_median']:.3g} / {eb['rot_median_deg']:.3g}° for {b['title']} ({bn}) against "
                f"{ew['trans_median']:.3g} / {ew['rot_median_deg']:.3g}° for {w['title']} ({wn})")
        if eb["trans_median"] < ew["trans_median"]:
            out.append(f"The baseline beats WSCLoc on this run: median error {pair}.")
        else:
            out.append(f"WSCLoc beats the baseline on this run: median error {pair}.")
    if not out:
        out.append(f"Best on this run: {models[best]['title']} ({best}).")
    if best != m.get("main"):
        out.append(f"`wscloc localize` uses {best} by default (the better one); predictions.txt holds {m.get('main')}, "
                   f"the others are in predictions_NAME.txt.")
    return " ".join(out)


def headline(m: dict) -> list[str]:
    """Two or three sentences a reader wants first."""
    out = []
    split = m.get("test_split")
    if split and split != "the dataset's test split":
        out.append(f"Evaluation frames: {split}.")
    main = m.get("models", {}).get(m.get("main"), {})
    e = main.get("errors")
    u = _unit(m)
    if e:
        out.append(f"{main['title']}: median error {e['trans_median']:.3g} {u} / {e['rot_median_deg']:.3g}° on "
                   f"{e['count']} test frames (mean {e['trans_mean']:.3g} {u} / {e['rot_mean_deg']:.3g}°).")
    base = [v for k, v in m.get("models", {}).items() if k != m.get("main") and v.get("kind") == "baseline" and v.get("errors")]
    if base:
        b = base[0]["errors"]
        out.append(f"{base[0]['title']} (baseline): {b['trans_median']:.3g} {u} / {b['rot_median_deg']:.3g}°.")
    lab = m.get("labels", {})
    e0 = (lab.get("initial") or {}).get("errors")
    e1 = (lab.get("refined") or {}).get("errors")
    if e0 and e1:
        out.append(f"Label error (median): {e0['trans_median']:.3g} {u} / {e0['rot_median_deg']:.3g}° initial → "
                   f"{e1['trans_median']:.3g} {u} / {e1['rot_median_deg']:.3g}° after WFT-NeRF.")
    te = ((m.get("psnr") or {}).get("test_views") or {}).get("psnr_mean")
    if te is not None:
        out.append(f"WFT-NeRF test-view PSNR {te:.2f} dB.")
    verdict = comparison(m)
    if verdict:
        out.append(verdict)
    return out


# -- the documents ---------------------------------------------------------------------------------

CSS = """
body{font-family:-apple-system,"Segoe UI",Roboto,Helvetica,Arial,sans-serif;max-width:1180px;margin:2em auto;
padding:0 1.2em;color:#222;line-height:1.45}
h1{font-size:1.6em;margin-bottom:.2em}h2{font-size:1.2em;margin-top:1.8em;border-bottom:1px solid #ddd;padding-bottom:.2em}
.meta{color:#666;font-size:.88em}.headline{background:#f4f7fb;border-left:4px solid #1f77b4;padding:.6em 1em;margin:1em 0}
.headline p{margin:.25em 0}.note{background:#fff8e5;border-left:4px solid #e0a800;padding:.4em 1em;margin:.5em 0;font-size:.92em}
table{border-collapse:collapse;margin:.6em 0;font-size:.88em}th,td{border:1px solid #ddd;padding:.3em .6em;text-align:right}
th{background:#f2f2f2}td:first-child,th:first-child,td:nth-child(2),th:nth-child(2){text-align:left}tbody tr:nth-child(even){background:#fafafa}
.foot{color:#666;font-size:.84em;max-width:60em}figure{margin:1em 0}figure img{max-width:100%;border:1px solid #eee}
figcaption{color:#555;font-size:.86em;margin-top:.3em}code{background:#f2f2f2;padding:0 .25em}
"""


def write_report(directory: str | Path, d: ReportData) -> dict:
    """Write the figures (PNG), report.md and report.html into ``directory``; returns
    {"html": "report.html", "markdown": "report.md", "figures": [file names]}."""

    directory = Path(directory)
    m = d.metrics
    figures: list[tuple[str, str, str, bytes]] = []  # (file, heading, caption, png)

    def add(file, heading, caption, png):
        if png is not None:
            atomic_write_bytes(directory / file, png)
            figures.append((file, heading, caption, png))

    where = "aligned to ground truth" if d.frame == "ground truth" else "in the label frame (no ground truth)"
    add("trajectories.png", "Camera positions (top-down)",
        f"Training cameras: ground truth and the initial / refined labels, each {where}; test split: each model's "
        f"predictions (mapped by its training-label Sim(3)) and the ground truth, with error segments.",
        plot_trajectories(d))
    add("error_cdf.png", "Cumulative error curves",
        "Fraction of test frames with an error below x, per model; dotted lines: the thresholds.", plot_cdf(d))
    add("confidence.png", "Refinement: error against confidence",
        "Each test frame's refined pose: its error (log scale) against its calibrated confidence; dotted: the "
        "threshold below which the answer falls back to the regressor.", plot_confidence(d))
    train_rows = [r for r in d.render_rows if r.title.startswith("training")]
    test_rows = [r for r in d.render_rows if r.title.startswith("test")]
    add("renders_train.png", "WFT-NeRF on training frames",
        "Real kept frames beside WFT-NeRF renders at their refined labels (own time and appearance codes) and "
        "rendered depth (metres when ground truth is known, else label units; black: nothing seen).", plot_render_rows(train_rows, "training frames"))
    add("renders_test.png", "WFT-NeRF on test frames",
        "Real test frames beside renders at the ground-truth pose (mapped into the label frame by the training "
        "frames' Sim(3); appearance from the test image's histogram), its depth, and a render at the main model's "
        "predicted pose: the closer it looks to the real frame, the better the localization.",
        plot_render_rows(test_rows, "test frames"))
    add("synthetic_views.png", "Synthetic views (random view synthesis)",
        "Top: source training frames; bottom: views rendered by WFT-NeRF at perturbed poses around them. "
        + d.synthetic_source, plot_synthetic(d.synthetic))

    title = f"wscloc evaluation: {Path(str(m.get('run', ''))).name}"
    stamp = time.strftime("%Y-%m-%d %H:%M")
    meta = f"run {m.get('run')} · data {m.get('data')} · wscloc {__version__} · {stamp} · device {m.get('device')}"
    heads = headline(m)
    tabs = tables(m)

    md = [f"# {title}", "", f"_{meta}_", ""]
    md += [f"> {h}" for h in heads] + ([""] if heads else [])
    md += [f"**Note:** {n}" for n in m.get("notes", [])] + ([""] if m.get("notes") else [])
    for heading, head, rows, foot in tabs:
        md += [f"## {heading}", "", _md_table(head, rows), ""] + ([f"_{foot}_", ""] if foot else [])
    for file, heading, caption, _ in figures:
        md += [f"## {heading}", "", f"![{heading}]({file})", "", f"_{caption}_", ""]
    md += ["Predictions (hloc format, world-to-camera in the label frame: arbitrary SfM units unless mapped by the "
           "Sim(3) in their .json): "
           + ", ".join(f"`{v['predictions']}`" for v in m.get("models", {}).values()) + "; all numbers: `metrics.json`.", ""]
    atomic_write_text(directory / "report.md", "\n".join(md))

    e = html.escape
    parts = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{e(title)}</title>"
             f"<meta name='viewport' content='width=device-width, initial-scale=1'><style>{CSS}</style></head><body>",
             f"<h1>{e(title)}</h1><p class='meta'>{e(meta)}</p>"]
    if heads:
        parts.append("<div class='headline'>" + "".join(f"<p>{e(h)}</p>" for h in heads) + "</div>")
    parts += [f"<div class='note'>{e(n)}</div>" for n in m.get("notes", [])]
    for heading, head, rows, foot in tabs:
        parts.append(f"<h2>{e(heading)}</h2>{_html_table(head, rows)}" + (f"<p class='foot'>{e(foot)}</p>" if foot else ""))
    for file, heading, caption, png in figures:
        uri = "data:image/png;base64," + base64.b64encode(png).decode("ascii")
        parts.append(f"<h2>{e(heading)}</h2><figure><img src='{uri}' alt='{e(heading)}'>"
                     f"<figcaption>{e(caption)}</figcaption></figure>")
    parts.append("<p class='foot'>Predictions (hloc format, world-to-camera in the label frame: arbitrary SfM units "
                 "unless mapped by the Sim(3) in their .json): "
                 + ", ".join(f"<code>{e(v['predictions'])}</code>" for v in m.get("models", {}).values())
                 + "; every number: <code>metrics.json</code>.</p></body></html>")
    atomic_write_text(directory / "report.html", "\n".join(parts))
    return {"html": "report.html", "markdown": "report.md", "figures": [f for f, *_ in figures]}
