"""What the evaluation report shows, gathered from a run once `wscloc.stages.eval` has
measured it: camera trajectories, renders of the radiance field, synthetic views.

`wscloc.report` draws a :class:`~wscloc.report.ReportData` and knows nothing about torch or
the radiance field; the renders are made here.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from .errors import WsclocError
from .geometry import align_poses_sim3, pose_errors, umeyama
from .io import read_image, read_json
from .metrics import MIN_ALIGNMENT_FRAMES
from .pose.config import RVSConfig
from .pose.data import load_labels
from .pose.rvs import VIEWS_FILE, label_units_per_metre, sample_perturbations
from .report import Panel, RenderRow, ReportData, SyntheticView

if TYPE_CHECKING:  # the evaluation imports this module when it writes the report
    from .stages.eval import Evaluation


def report_data(ev: Evaluation, log) -> ReportData:
    """The report of an evaluation: trajectories always; renders and synthetic views when the
    run has a radiance field."""
    d = ReportData(metrics=ev.metrics, frame="ground truth" if ev.metrics["ground_truth"] else "label frame")
    _trajectories(ev, d)
    d.model_titles = {m.name: m.title() for m in ev.models}
    if ev.renderer is None:
        return d
    t0 = time.perf_counter()
    cfg = ev.cfg
    if cfg.render_frames > 0:
        to_label = _ground_truth_to_label_frame(ev)
        d.render_rows += _training_renders(ev, to_label)
        d.render_rows += _test_renders(ev, to_label)
    if cfg.synthetic_views > 0:
        d.synthetic, d.synthetic_source = _cached_synthetic_views(ev) or _rendered_synthetic_views(ev)
    log(f"eval: report renders in {time.perf_counter() - t0:.1f} s")
    return d


def _spread(n: int, k: int) -> list[int]:
    """Up to k indices spread evenly over range(n), first and last included."""
    if n <= 0 or k <= 0:
        return []
    return sorted(set(np.linspace(0, n - 1, min(k, n)).round().astype(int).tolist()))


def _render_size(intr, width: int):
    if intr.width <= width:
        return intr
    w = int(width)
    return intr.scaled(w, max(1, round(intr.height * w / intr.width)))


def _test_order(ev: Evaluation) -> list[int]:
    return sorted(range(len(ev.test)), key=lambda i: (ev.test[i].sequence, ev.test[i].time_index))


def _trajectories(ev: Evaluation, d: ReportData) -> None:
    """Camera centres of the training frames (ground truth, each label set after its own
    Sim(3)) and of the test frames (ground truth, each model's aligned predictions)."""
    gt_ok = ev.metrics["ground_truth"]
    seq_of = {f.name: f.sequence for f in ev.train}
    order = sorted(ev.train, key=lambda f: (f.sequence, f.time_index))
    if gt_ok:
        known = [f for f in order if f.gt_c2w is not None]  # a dense-SfM reference may miss a few
        d.train_positions["ground truth"] = (np.stack([f.gt_c2w[:3, 3] for f in known]), [f.sequence for f in known])
    for kind in ("initial", "refined"):
        labels = ev.label_sets.get(kind)
        if labels is None:
            try:
                labels = load_labels(ev.run, kind)
            except WsclocError:
                continue
        names = [f.name for f in order if f.name in labels]
        P = np.stack([labels[n] for n in names])
        q = ev.quality.get(kind)
        if gt_ok:
            if not q or "alignment" not in q:
                continue
            a = q["alignment"]
            P = np.asarray(align_poses_sim3(P, a["scale"], np.asarray(a["rotation"]), np.asarray(a["translation"])))
        d.train_positions[kind] = (P[:, :3, 3], [seq_of[n] for n in names])
    test, test_order = ev.test, _test_order(ev)
    has = [i for i in test_order if test[i].gt_c2w is not None]
    if gt_ok and has:
        d.test_gt = (np.stack([test[i].gt_c2w[:3, 3] for i in has]), [test[i].sequence for i in has])
        for m in ev.models:
            if m.name in ev.aligned_pred:
                d.test_predictions[m.title() + f" [{m.name}]"] = ev.aligned_pred[m.name][has, :3, 3]
    else:
        for m in ev.models:
            d.test_predictions[m.title() + f" [{m.name}]"] = ev.predictions[m.name][test_order, :3, 3]


def _ground_truth_to_label_frame(ev: Evaluation):
    """The ground-truth frame -> label frame Sim(3) of the radiance field's training frames:
    test poses to render, depth in metres; None without ground truth or with degenerate
    centres.  Fitted on every training frame with ground truth, interpolated labels included
    (the nerf stage's test-view PSNR leaves those out)."""
    r = ev.renderer
    fit = [f for f in ev.train if f.name in r.index and f.gt_c2w is not None]
    if not ev.metrics["ground_truth"] or len(fit) < MIN_ALIGNMENT_FRAMES:
        return None
    refined = np.stack([r.refined_c2w(f.name) for f in fit])
    try:
        return umeyama(np.stack([f.gt_c2w[:3, 3] for f in fit]), refined[:, :3, 3], with_scale=True)
    except WsclocError:
        return None


def _depth_unit(to_label) -> tuple[float, str]:
    return (1.0 / float(to_label[0]), "m") if to_label is not None else (1.0, "label units")


def _training_renders(ev: Evaluation, to_label) -> list[RenderRow]:
    """Training frames at their refined labels, with their own codes."""
    r, cfg = ev.renderer, ev.cfg
    depth_scale, depth_unit = _depth_unit(to_label)
    train_by_name = {f.name: f for f in ev.train}
    names = [n for n in r.names if n in train_by_name]
    rows = []
    for i in _spread(len(names), cfg.render_frames):
        f = train_by_name[names[i]]
        K = _render_size(f.intrinsics, cfg.render_width)
        out = r.render(r.refined_c2w(f.name), K, r.codes_for_frame(f.name))
        rows.append(RenderRow(f"training frame {f.name}", [
            Panel("real frame", read_image(ev.run.image_path(f))),
            Panel("WFT-NeRF at the refined label", out.rgb[0]),
            Panel(f"depth ({depth_unit})", out.depth[0] * depth_scale, "depth"),
        ]))
    return rows


def _test_renders(ev: Evaluation, to_label) -> list[RenderRow]:
    """Test frames at the ground-truth pose mapped into the label frame, and at the main
    model's prediction."""
    r, cfg, main = ev.renderer, ev.cfg, ev.main
    depth_scale, depth_unit = _depth_unit(to_label)
    errs = {p["name"]: p for p in ev.metrics["models"][main.name].get("per_frame", [])}
    test_order = _test_order(ev)
    rows = []
    for i in [test_order[k] for k in _spread(len(test_order), cfg.render_frames)]:
        f = ev.test[i]
        K = _render_size(f.intrinsics, cfg.render_width)
        panels = [Panel("real test frame", read_image(ev.run.image_path(f)))]
        P_pred = ev.predictions[main.name][i]
        if to_label is not None and f.gt_c2w is not None:
            P_gt = np.asarray(align_poses_sim3(f.gt_c2w[None], *to_label))[0]
            codes = r.codes_from_histogram(f.histogram, like_frame=r.nearest_frame(P_gt))
            out = r.render(np.stack([P_gt, P_pred]), K, codes)
            e = errs.get(f.name)
            off = f"\n({e['translation']:.3g} m, {e['rotation_deg']:.3g}° off)" if e else ""
            panels += [Panel("WFT-NeRF at the\nground-truth pose", out.rgb[0]),
                       Panel(f"its depth ({depth_unit})", out.depth[0] * depth_scale, "depth"),
                       Panel(f"WFT-NeRF at the {main.title()}\nprediction{off}", out.rgb[1])]
        else:
            codes = r.codes_from_histogram(f.histogram, like_frame=r.nearest_frame(P_pred))
            out = r.render(P_pred, K, codes)
            panels += [Panel(f"WFT-NeRF at the\n{main.title()} prediction", out.rgb[0]),
                       Panel(f"its depth ({depth_unit})", out.depth[0] * depth_scale, "depth")]
        rows.append(RenderRow(f"test frame {f.name}", panels))
    return rows


def _cached_synthetic_views(ev: Evaluation) -> tuple[list[SyntheticView], str] | None:
    """The cached random-view-synthesis views of the first model that has them."""
    train_by_name = {f.name: f for f in ev.train}
    for m in ev.models:
        rounds = sorted((m.path / "rvs").glob(f"round_*/{VIEWS_FILE}"))
        if not rounds:
            continue
        meta = read_json(rounds[-1])
        entries = meta.get("views") or []
        labels = ev.label_sets.get(m.labels) or {}
        scale = (ev.metrics["models"][m.name].get("alignment") or {}).get("scale")
        out = []
        for k in _spread(len(entries), ev.cfg.synthetic_views):
            e = entries[k]
            src = train_by_name.get(e["source"])
            if src is None:
                continue
            view = read_image(rounds[-1].parent / e["image"])
            cap = ""
            if e["source"] in labels:
                tr, rot = pose_errors(np.asarray(e["c2w"]), labels[e["source"]])
                tr = float(tr) * scale if scale else float(tr)
                cap = f"moved {tr:.3g} {'m' if scale else 'label units'}, turned {float(rot):.3g}°"
            out.append(SyntheticView(e["source"], read_image(ev.run.image_path(src)), view, cap))
        if out:
            return out, (f"Cached views of {m.name} (round {meta.get('round')}, rendered by the frozen WFT-NeRF with "
                         f"their source frame's time and appearance codes)")
    return None


def _rendered_synthetic_views(ev: Evaluation) -> tuple[list[SyntheticView], str]:
    """Views rendered now at perturbed refined training poses (the pose stage's perturbation,
    its default ranges), when no model cached any."""
    r, cfg = ev.renderer, ev.cfg
    train_by_name = {f.name: f for f in ev.train}
    rv = RVSConfig()
    names = [n for n in r.names if n in train_by_name]
    refined = r.refined_c2w()
    P = np.stack([refined[r.index[n]] for n in names])
    gt = np.stack([train_by_name[n].gt_c2w for n in names]) if all(train_by_name[n].gt_c2w is not None for n in names) else None
    upm, _ = label_units_per_metre(P, gt, rv)
    pick = _spread(len(names), cfg.synthetic_views)
    views, src = sample_perturbations(P[pick], 1, rv.translation_m * upm, rv.rotation_deg,
                                      np.random.default_rng(cfg.seed))
    out = []
    for v, j in zip(views, src):
        n = names[pick[j]]
        f = train_by_name[n]
        K = _render_size(f.intrinsics, cfg.render_width)
        img = r.render(v, K, r.codes_for_frame(n)).rgb[0]
        tr, rot = pose_errors(v, P[pick[j]])
        out.append(SyntheticView(n, read_image(ev.run.image_path(f)), img,
                                 f"moved {float(tr) / upm:.3g} m, turned {float(rot):.3g}°"))
    return out, (f"No cached views: rendered now at perturbed refined poses (uniform per axis, +-{rv.translation_m:g} m, "
                 f"+-{rv.rotation_deg:g} deg) with the source frame's codes")
