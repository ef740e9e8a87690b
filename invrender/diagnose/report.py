"""The diagnosis as pictures: heatmap PNGs over the photos and a self-contained HTML report
(images inline as base64 PNG, no external files or scripts)."""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path

import numpy as np

from .where import FLOOR_STATUS

_INFERNO = np.array([[0, 0, 4], [40, 11, 84], [101, 21, 110], [159, 42, 99], [212, 72, 66],
                     [245, 125, 21], [250, 193, 39], [252, 255, 164]], np.float32) / 255.0
"""Eight samples of matplotlib's 'inferno' colour map (perceptually uniform), interpolated."""


def colormap(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0) * (len(_INFERNO) - 1)
    i = np.minimum(t.astype(int), len(_INFERNO) - 2)
    f = (t - i)[..., None]
    return _INFERNO[i] * (1 - f) + _INFERNO[i + 1] * f


def heatmap_rgb(values: np.ndarray, photo_linear: np.ndarray, scale: float) -> np.ndarray:
    """sRGB ``[H, W, 3]`` in [0, 1]: *values* / *scale* in 'inferno', blended over the grey photo."""
    from ..data.image_io import linear_to_srgb

    grey = linear_to_srgb(np.clip(photo_linear, 0, 1)).mean(-1, keepdims=True)
    t = np.clip(values / max(scale, 1e-12), 0, 1)[..., None]
    alpha = np.clip(t * 1.5, 0, 1) * 0.85
    return (1 - alpha) * grey * 0.8 + alpha * colormap(t[..., 0])


def map_scale(values: np.ndarray, domain: np.ndarray) -> float:
    """The heatmap scale of a ``[V, H, W]`` map: its 99th percentile inside *domain* (each map
    its own: the residual on the where-map's scale saturated up to 29 % of the pixels)."""
    inside = values[domain] if domain.any() else values.reshape(-1)
    q = float(np.quantile(inside, 0.99)) if inside.size else 0.0
    return q if q > 0 else 1.0


def heatmap_png(path: Path, values: np.ndarray, photo_linear: np.ndarray, scale: float) -> None:
    from ..data.image_io import write_png

    write_png(path, encoded=heatmap_rgb(values, photo_linear, scale))


def _png_b64(encoded: np.ndarray) -> str:
    import imageio.v3 as iio

    buf = io.BytesIO()
    iio.imwrite(buf, (np.clip(encoded, 0, 1) * 255 + 0.5).astype(np.uint8), extension=".png")
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _img(encoded: np.ndarray, title: str) -> str:
    return (f'<figure><img src="data:image/png;base64,{_png_b64(encoded)}" width="{2 * encoded.shape[1]}">'
            f"<figcaption>{html.escape(title)}</figcaption></figure>")


def _fmt(x, nd=4) -> str:
    if x is None:
        return "–"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, (int, np.integer)):
        return str(x)
    if isinstance(x, float):
        return f"{x:.{nd}g}"
    return html.escape(str(x))


def _noise_section(noise: dict | None) -> str:
    """The measured noise profile as an inline log-log SVG plot (white-noise variance and the
    floor's against linear intensity) with the fitted model and the slopes."""
    if not noise or not noise.get("profile") or len(noise["profile"]["intensity"]) < 2:
        return ""
    prof = noise["profile"]
    x = np.asarray(prof["intensity"], float)
    series = [("measured white noise", np.asarray(prof["white_variance"], float), "#d6604d"),
              ("floor", np.asarray(prof["floor_variance"], float), "#4393c3"),
              ("read + shot x", noise["read_variance"] + noise["shot_variance_per_unit"] * x, "#999999")]
    positive = [s[1][s[1] > 0] for s in series if (s[1] > 0).any()]
    if not positive or (x <= 0).any():
        why = ("the residual's structure grows at least as much under 2 x 2 averaging as white noise would shrink "
               "(it hides whatever noise the photos have: a polished metal's reflections do this), or the photos "
               "are noise-free" if noise.get("floor_status") == "masked_by_structure" else "the profile is zero")
        return (f"<h2>Noise</h2><p>No white noise measurable in any intensity bin: {html.escape(why)}. "
                "The floor is 0 (8-bit quantisation only, for LDR photos).</p>")
    ys = np.concatenate(positive)
    w, h, pad = 360, 220, 40
    lx0, lx1 = np.log10(x.min()), np.log10(x.max()) + 1e-9
    ly0, ly1 = np.log10(ys.min()), np.log10(ys.max()) + 1e-9

    def pt(xv, yv):
        return (pad + (np.log10(xv) - lx0) / (lx1 - lx0) * (w - 2 * pad),
                h - pad - (np.log10(yv) - ly0) / (ly1 - ly0) * (h - 2 * pad))

    svg = [f"<svg width='{w}' height='{h}' style='border:1px solid #ccc'>",
           f"<text x='{w / 2}' y='{h - 8}' font-size='11' text-anchor='middle'>linear intensity (log)</text>",
           f"<text x='12' y='{h / 2}' font-size='11' transform='rotate(-90 12 {h / 2})' text-anchor='middle'>variance (log)</text>"]
    for k, (name, y, col) in enumerate(series):
        keep = y > 0
        if keep.sum() < 2:
            continue
        pts = " ".join(f"{a:.1f},{b:.1f}" for a, b in (pt(xv, yv) for xv, yv in zip(x[keep], y[keep])))
        svg.append(f"<polyline points='{pts}' fill='none' stroke='{col}' stroke-width='2'/>")
        svg.append(f"<text x='{pad + 4}' y='{14 + 13 * k}' font-size='11' fill='{col}'>{html.escape(name)}</text>")
    svg.append("</svg>")
    slopes = noise.get("log_slopes_dark_bright")
    text = ("" if not slopes else f" Log-log slope over the darker half {slopes[0]:.2f}, over the brighter half "
            f"{slopes[1]:.2f}: a linear sensor's noise (and Monte Carlo noise) grows about linearly or faster at the "
            "bright end; a response curve flattens it there.")
    return ("<h2>Noise</h2><p>Pixel-scale white noise of the training residual per intensity bin, against the floor. "
            f"Fitted: var = {noise['read_variance']:.3g} + {noise['shot_variance_per_unit']:.3g} x.{html.escape(text)}</p>"
            + "".join(svg))


def _parallax_text(lp: dict | None) -> str:
    """The distant-light limit (:func:`invrender.diagnose.limits.light_parallax`) in words."""
    if not lp:
        return ""
    radii = ", ".join(f"{r['radius']:g}: {_fmt(r['gap_closed'], 3)}" for r in lp["radii"])
    return ("<p>A light at a finite distance: the whole light refitted from scratch on the same basis, at infinity "
            f"(closes {_fmt(lp['distant_gap_closed'], 3)} of the held-out gap) and on spheres about the object "
            f"(radius in bounding radii: gap closed {radii}). The best sphere, radius {lp['best_radius']:g}, closes "
            f"{_fmt(lp['beyond_distant_gap_closed'], 3)} beyond the distant refit on the same pixels (standard error "
            f"{_fmt(lp['beyond_distant_se'], 3)}). A clear margin says the object sees a room near enough for "
            "parallax, which the model's distant light cannot hold; none, that the gap is not the light's "
            "distance.</p>")


def _limits_section(limits: dict | None) -> str:
    """The model's own limits (:mod:`invrender.diagnose.limits`), which are not effects."""
    lr = (limits or {}).get("light_resolution")
    if not lr:
        return ""
    region = lr.get("region_gap_closed")
    return ("<h2>The model's own limits (not effects, never the verdict)</h2>"
            f"<p>A finer light ({lr['lobes']} fixed SG lobes of sharpness {lr['lobe_sharpness']:.0f} added to the fitted "
            f"light, geometry and material unchanged, fitted on the training views' sampled pixels) closes "
            f"{_fmt(lr['gap_closed'], 3)} of the held-out gap on {lr['pixels_scored']} sampled pixels"
            + (f", {_fmt(region, 3)} inside the gap region" if region is not None else "")
            + f"; a per-channel gain fitted the same way closes {_fmt(lr['gain_gap_closed'], 3)} (the finer light "
            f"{_fmt(lr['beyond_gain_gap_closed'], 3)} beyond it, standard error {_fmt(lr['beyond_gain_se'], 3)}). "
            + (f"The fitted BRDF on these pixels: roughness median {lr['roughness_median']:.2f}, metallic median "
               f"{lr['metallic_median']:.2f}; a rough lobe blurs any finer light. " if "roughness_median" in lr else "")
            + "A large share here says the fitted light is too coarse for what the object reflects; none, with a rough "
            "fitted BRDF, that the material cannot show what a finer light would add.</p>"
            + _parallax_text((limits or {}).get("light_parallax")))


def _stopped_stages_note(stages: dict | None, run: str | None) -> str:
    """A warning paragraph when a stage of the run did not run to its end (``report["stages"]``),
    with how to finish each (:func:`~invrender.optim.evaluate.finish_hint`, read from the run)."""
    from ..optim.evaluate import finish_hint

    stopped = {k: v for k, v in (stages or {}).items() if v != "complete"}
    if not stopped:
        return ""
    hints = " ".join(f"To finish the {k} stage, {finish_hint(run, k)}." for k in stopped) if run else ""
    return ("<p style='color:#b2182b'><b>The run's "
            + ", ".join(f"{html.escape(k)} stage is {html.escape(v)}" for k, v in stopped.items())
            + "</b>: the model diagnosed is what its steps so far made, and part of the gap may be the fit's "
              f"unfinished work. {html.escape(hints)}</p>")


def _short_git(git: str | None) -> str:
    """The report's git hash shortened to 10 digits, its ``-dirty`` mark kept."""
    if not git:
        return "unknown (not a git checkout)"
    return git[:10] + ("-dirty" if git.endswith("-dirty") else "")


def _refined_cameras_note(report: dict) -> str:
    """When the verdict is ``pose_error``: what the camera refinement found and where its
    cameras are."""
    if report["verdict"]["effect"] != "pose_error":
        return ""
    row = next((r for r in report["effects"] if r["name"] == "pose_error"), None)
    p = (row or {}).get("params") or {}
    if "cameras_file" not in p:
        return ""
    motion = float(np.median(p["per_view_shift_px"])) if p.get("per_view_shift_px") else None
    return (f"<p>The refined cameras move the image by {_fmt(motion, 3)} px from the written ones (median over the "
            f"views); they are turned by {_fmt(p.get('median_rotation_deg'), 3)}&deg; and moved by "
            f"{_fmt(p.get('median_translation'), 4)} normalised units (a turn and a move that orbit the object trade "
            "against each other; the image motion is what the photos fix). "
            f"They are in <code>{html.escape(p['cameras_file'])}</code>: put it beside the photos in place of their "
            "<code>cameras.npz</code> and fit again, or fit with <code>--train-cameras</code>.</p>")


def _own_capture_note(own: dict | None) -> str:
    """The part of the gap these captures add to the model's own error (``gap.own_capture``)."""
    if not own:
        return ""
    if own.get("share") is None:
        return f"<p>Against the run's own captures: not measured ({html.escape(str(own.get('reason')))}).</p>"
    held = own.get("share_heldout")
    held_note = "" if held is None else (
        f" On the run's held-out views alone (whose own photos the fit never saw) the share is {held:.2f}.")
    return (f"<p>On the scored pixels the model leaves its own captures "
            f"(<code>{html.escape(own['dataset'])}</code>) an L1 of {own['l1_own']:.5f} and these captures "
            f"{own['l1']:.5f} (floor {own['floor_l1']:.5f}): {own['share']:.2f} of their gap is what they add to "
            f"the model's own error, the most any effect of theirs can close.{held_note}</p>")


def _share_row(r: dict, scale: float = 200.0) -> str:
    """A table row of a region's residual share against its area share, with bars."""
    return (f"<tr><td>{html.escape(r['name'])}</td><td>{r['residual_share']:.3f}</td><td>{r['area_share']:.3f}</td>"
            f"<td>{r['concentration']:.2f}</td><td style='text-align:left'>"
            f"<span class='bar' style='width:{scale * r['residual_share']:.0f}px'></span><br>"
            f"<span class='bar2' style='width:{scale * r['area_share']:.0f}px'></span></td></tr>")


def write_html(path: Path, report: dict, ctx, where: np.ndarray) -> None:
    from ..data.image_io import linear_to_srgb

    buf = ctx.buf
    gap, verdict = report["gap"], report["verdict"]
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>invrender diagnosis</title><style>",
             "body{font-family:sans-serif;margin:2em;max-width:1200px}table{border-collapse:collapse;margin:1em 0}"
             "td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}th{background:#eee}td:first-child{text-align:left}"
             "figure{display:inline-block;margin:4px}figcaption{font-size:80%;text-align:center}"
             ".bar{background:#d6604d;height:10px;display:inline-block}.bar2{background:#999;height:10px;display:inline-block}"
             "</style></head><body>",
             "<h1>Sim-to-real gap diagnosis</h1>",
             f"<p>run <code>{html.escape(str(report.get('run')))}</code>, captures <code>{html.escape(str(report.get('dataset')))}</code>"
             f", git {html.escape(_short_git(report.get('git')))}</p>",
             _stopped_stages_note(report.get("stages"), report.get("run")),
             f"<h2>Verdict: {html.escape(verdict['effect'])}{' (absorbed by the fit)' if verdict.get('absorbed') else ''}</h2>",
             f"<p>gap closed on held-out pixels {_fmt(verdict['gap_closed'], 3)}, confidence {_fmt(verdict['confidence'], 3)}."
             f" Gap: PSNR {gap['psnr']:.2f} dB, L1 {gap['l1']:.5f} (noise floor {gap['floor_l1']:.5f}).</p>",
             (f"<p>{html.escape(verdict['reason'])}.</p>" if verdict.get("reason") else ""),
             _own_capture_note(gap.get("own_capture")),
             (f"<p>Noise floor: {html.escape(FLOOR_STATUS[gap['floor_status']])}.</p>"
              if gap.get("floor_status", "measured") != "measured" else ""),
             _refined_cameras_note(report),
             (f"<p>The light/material scale refit alone (per-channel gain "
              f"{html.escape(str(report['scale_refit']['rgb_gain']))}) closes {_fmt(report['scale_refit']['gap_closed'], 3)}"
              f" of the gap; every extension includes it.</p>" if report.get("scale_refit") else ""),
             "<h2>Where</h2><p>Share of the residual against share of the pixels (red: residual, grey: area), "
             "ranked by concentration (residual share / area share; regions under 1 % of the pixels come last, "
             "their ratio is noise).</p><table><tr><th>region</th><th>residual share</th><th>area share</th>"
             "<th>concentration</th><th></th></tr>"]
    parts += [_share_row(r) for r in report["where"]["regions"]]
    views = report["where"].get("views") or []
    if views:
        shown = views if len(views) <= 12 else views[:8] + views[-4:]
        parts.append("</table><p>Per view, ranked the same way" + (f" ({len(shown)} of {len(views)}: the 8 most and "
                     f"4 least concentrated; all in <code>report.json</code> <code>where.views</code>)"
                     if len(shown) < len(views) else "") + ", and per colour channel:</p><table><tr><th>view</th>"
                     "<th>residual share</th><th>area share</th><th>concentration</th><th></th></tr>")
        parts += [_share_row(r, scale=200 * len(views) / 4) for r in shown]
    parts += [_share_row(r) for r in report["where"].get("channels") or [] if "concentration" in r]
    parts.append("</table><h2>Which, and how far</h2><p>Sorted by held-out shrink of the L1 residual. "
                 "Gap closed = (L_base - L_with) / (L_base - L_floor). Scored on "
                 + html.escape(str(gap.get("scoring", "the run's held-out views"))) + ".</p><table><tr><th>effect</th><th>signature</th>"
                 "<th>supported</th><th>L1 before</th><th>L1 after</th><th>PSNR before</th><th>PSNR after</th>"
                 "<th>gap closed</th><th>beyond the scale refit</th><th>in gap region</th></tr>")
    for r in report["effects"]:
        if r.get("skipped"):
            parts.append(f"<tr><td>{html.escape(r['name'])}</td><td colspan=9>skipped ({html.escape(r['skipped'])})</td></tr>")
            continue
        if (r.get("params") or {}).get("already_modelled"):  # shadowing: the base model traces shadow rays
            parts.append(f"<tr><td>{html.escape(r['name'])}</td><td colspan=9 style='text-align:left'>already in the "
                         f"model (its renders trace shadow rays): nothing to add, gap closed 0</td></tr>")
            continue
        parts.append("<tr>" + "".join(f"<td>{_fmt(x)}</td>" for x in [
            r["name"], r["signature"], r["supported"], r["l1_before"], r["l1_after"], r["heldout_psnr_before"],
            r["heldout_psnr_after"], r["gap_closed"], r.get("beyond_scale_gap_closed"), r.get("region_gap_closed")])
            + "</tr>")
    parts.append("</table>")
    for r in report["effects"]:
        ft = r.get("fine_tune") or {}
        if "frozen" in ft:
            how = (f"captures fitted again from scratch with the training poses refined ({ft['geometry_steps']} "
                   f"geometry and {ft['steps']} material steps, in a new run)" if "geometry_steps" in ft else
                   f"material and light fine-tuned for {ft['steps']} steps to the photos with its change taken out "
                   f"(in a copy of the run)")
            parts.append(f"<p>{html.escape(r['name'])}: scored with the run's {how}; on the "
                         f"fitted model it closes {_fmt(ft['frozen']['gap_closed'], 3)}, the "
                         f"{'refitted' if 'geometry_steps' in ft else 'fine-tuned'} model without it "
                         f"{_fmt(ft['model_alone_gap_closed'], 3)}.</p>")
        elif ft.get("skipped"):
            parts.append(f"<p>{html.escape(r['name'])}: the fine-tune was skipped ({html.escape(ft['skipped'])}).</p>")
    parts.append(_limits_section(report.get("model_limits")))
    parts.append(_noise_section(report.get("noise")))
    err = np.abs(buf.photo - ctx.base).mean(-1)
    err_scale, where_scale = map_scale(err, ctx.split.domain), map_scale(where, ctx.split.domain)
    parts.append(f"<h2>Views</h2><p>photo · model · |residual| (colour scale 0 to {err_scale:.4g}, linear "
                 f"radiance) · where (0 to {where_scale:.4g}; where = "
                 + html.escape(str(report["where"].get("map_source", ""))) + "); each scale is its map's 99th "
                 "percentile over the analysed pixels.</p>")
    worst = list(np.argsort([-float(err[v][ctx.split.domain[v]].mean()) for v in range(buf.n_views)])[:2])
    held = list(ctx.split.held)
    shown = held[::max(1, len(held) // 4)][:4]  # cross-fitted: every view is held out; show 4 of them
    for v in list(dict.fromkeys(shown + worst)):
        tag = "held out" if v in ctx.split.held else "worst"
        parts.append(f"<div><b>view {buf.view_ids[v]}</b> ({tag})<br>")
        parts.append(_img(linear_to_srgb(np.clip(buf.photo[v], 0, 1)), "photo"))
        parts.append(_img(linear_to_srgb(np.clip(ctx.base[v], 0, 1)), "model"))
        parts.append(_img(heatmap_rgb(err[v], buf.photo[v], err_scale), "|photo - model|"))
        parts.append(_img(heatmap_rgb(where[v], buf.photo[v], where_scale), "where"))
        parts.append("</div>")
    t = report["timings"]
    parts.append("<p>Timings: " + ", ".join(f"{html.escape(k.replace('_', ' '))} {v:.0f} s" for k, v in t.items())
                 + ".</p></body></html>")
    path.write_text("".join(parts))
