"""Validate `invrender diagnose` on captures whose effect it is not told.

    python scripts/validate_diagnosis.py [--scenes knot] [--effects all] [--strengths 0.5,1]
        [--seeds 1] [--first-seed 1] [--clean 2] [--mode full|shared] [--fit-iters N] [--out runs/validate]
        [--benchmarks docs/benchmarks.md]

For every scene, effect and strength multiplier (x the effect's default strength) a
capture is made with `invrender synth` (seed varied per case), plus `--clean` captures with
no effect. The seeds are `F + k + 10 i` for the k-th capture at the i-th strength and
`99 + F + k` for the k-th clean capture, with F = `--first-seed` (1 by default): another F
gives captures of the same protocol that no earlier run has seen (other random effect
parameters and render noise; the cameras are the scene's). Then

* `--mode full` (the protocol of the issue): every case is fitted with the default `fit`
  (geometry + material; `--fit-iters` shortens the geometry stage) and diagnosed;
* `--mode shared` (fast): the scene is fitted once, on its first clean capture, and every
  case is diagnosed against that fit. The detectors and extensions see the effect at full
  size, where a fit to the affected photos would have absorbed part of it, so this is an
  easier test than `full`; it is labelled as such in the output.

Prints and writes (OUT/results.json, OUT/summary.md, and with --benchmarks the section
between `<!-- validate_diagnosis:MODE:begin -->` and `<!-- validate_diagnosis:MODE:end -->` of that
file, one section per mode): the confusion matrix, top-1 / top-2 accuracy, per-effect accuracy, localisation IoU
(top 10 % of `where/` against top 10 % of |gt/effect|) and the gap closed for the true
effect; in shared mode also the true effect's share of the gap (the gap closed by taking the
true effect out of the photos; the rest is the model's own error). Cases that earlier runs
of the same mode left in OUT/results.json are kept and summarised with this run's (a case run again replaces its earlier result), so a protocol can
be run in parts; captures and fits already in OUT are reused.
"""
from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np

import invrender  # noqa: F401  (libLLVM before drjit)
from invrender import synth
from invrender.data.image_io import read_exr, read_exr_channels
from invrender.diagnose.core import DiagnoseConfig, SharedRenders, diagnose
from invrender.synthetic.effects import EFFECTS

ROOT = Path(__file__).resolve().parents[1]


def top_iou(a: np.ndarray, b: np.ndarray, frac: float = 0.1) -> float:
    ta = a >= np.quantile(a, 1 - frac)
    tb = b >= np.quantile(b, 1 - frac)
    return float((ta & tb).sum() / max((ta | tb).sum(), 1))


def localisation(diag_dir: Path, case_dir: Path, view_ids) -> float | None:
    """Mean top-10 % IoU of ``where/`` against |gt/effect| over the scored views that show
    the effect: a view whose effect map is 0 (the bowl's interreflection seen from below,
    where only its convex outside is in view) has nothing to localise. None for clean
    captures and where no scored view shows the effect."""
    ious = []
    for vid in view_ids:
        gt = case_dir / "gt" / "effect" / f"{vid:04d}.exr"
        if not gt.exists():
            return None
        g = np.abs(read_exr(gt)).mean(-1)
        if g.max() <= 0:
            continue
        w = read_exr(diag_dir / "where" / f"{vid:04d}.exr", names=("Y",))[..., 0]
        ious.append(top_iou(w, g))
    return float(np.mean(ious)) if ious else None


def scored_residual_and_effect(diag_dir: Path, case_dir: Path, rep: dict) -> list | None:
    """Per view of the report's ``gap.heldout_views``: ``(r, e)``, the report's residual photo -
    model (``residual/``) and the capture's ``gt/effect``, each ``[n, 3]`` at the pixels the
    report scores (the ``scored`` channel). None where a view lacks either."""
    views = []
    for vid in rep["gap"]["heldout_views"]:
        gt = case_dir / "gt" / "effect" / f"{vid:04d}.exr"
        if not gt.exists():
            return None
        ch = read_exr_channels(diag_dir / "residual" / f"{vid:04d}.exr")
        if "scored" not in ch:
            return None
        m = ch["scored"] > 0.5
        views.append((np.stack([ch["R"], ch["G"], ch["B"]], -1)[m], read_exr(gt)[..., :3][m]))
    return views


def true_effect_share(diag_dir: Path, case_dir: Path, rep: dict) -> float | None:
    """The true effect's share of the gap: the gap closed if the capture's effect
    (``gt/effect``) were taken out of the photos, (L_base - L_without) / (L_base - L_floor) on
    the pixels the report scores (the ``scored`` channel of ``residual/``); the rest of the gap
    is the model's own error. An extension can close more than this share, since its gain
    refit also corrects part of that error. Only meaningful in shared mode, where the fit never
    saw the effect (a fit to the effect's photos has absorbed part of it). None for clean
    cases and reports without the channel (``scripts/effect_share_decomposition.py`` splits it
    into the effect's size and its alignment with the model's error)."""
    views = scored_residual_and_effect(diag_dir, case_dir, rep)
    if views is None:
        return None
    tot0 = tot1 = n = 0.0
    for r, e in views:
        tot0 += float(np.abs(r).mean(-1).sum())
        tot1 += float(np.abs(r - e).mean(-1).sum())
        n += float(len(r))
    if n == 0:
        return None
    l0, l1 = tot0 / n, tot1 / n
    return float((l0 - l1) / max(l0 - rep["gap"]["floor_l1"], 1e-9))


def clean_seed(first_seed: int, k: int = 0) -> int:
    """Seed of the k-th clean capture of a run with ``--first-seed`` *first_seed*."""
    return 99 + first_seed + k


def case_name(scene: str, effect: str, mult: float, seed: int) -> str:
    """A case's directory name under OUT/cases, OUT/fits and OUT/diagnoses."""
    return f"{scene}-{effect}-{mult:g}-s{seed}" if effect != "none" else f"{scene}-clean-s{seed}"


def fit_case(case: Path, run: Path, fit_iters: int | None, material_iters: int | None) -> None:
    """The default `invrender fit` (geometry, then material and light), iterations optionally shortened."""
    from invrender.optim.material import MaterialFitConfig, fit_material, material_stage_complete
    from invrender.optim.trainer import fit

    if material_stage_complete(run):
        return
    shutil.rmtree(run, ignore_errors=True)
    fit(str(case), str(run), quiet=True, iters_override=fit_iters)
    mc = MaterialFitConfig() if material_iters is None else MaterialFitConfig(iters=material_iters)
    fit_material(run, mc=mc, quiet=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="knot")
    ap.add_argument("--effects", default="all")
    ap.add_argument("--strengths", default="0.5,1")
    ap.add_argument("--seeds", type=int, default=1, help="captures per (scene, effect, strength)")
    ap.add_argument("--first-seed", type=int, default=1,
                    help="seeds of new captures: F + k + 10 x (strength index), clean ones 99 + F + k")
    ap.add_argument("--clean", type=int, default=2)
    ap.add_argument("--mode", choices=["full", "shared"], default="full")
    ap.add_argument("--fit-iters", type=int, default=None, help="geometry steps (default: the fit's own)")
    ap.add_argument("--material-iters", type=int, default=None, help="material-stage steps (default: the fit's own)")
    ap.add_argument("--shared-run", default=None, help="--mode shared: an existing run fitted on a clean capture "
                    "of the (single) scene with the same cameras, instead of fitting one")
    ap.add_argument("--out", default="runs/validate")
    ap.add_argument("--benchmarks", default=None)
    ap.add_argument("--rescore", action="store_true",
                    help="recompute the verdicts of the reports already in --out/diagnoses with the current "
                         "verdict rule (no synthesis, fitting or analysis) and summarise them")
    ap.add_argument("--merge", default="",
                    help="with --rescore: more --out directories (comma-separated, same mode) whose stored "
                         "reports are re-scored too and summarised with --out's in one table")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.merge and not args.rescore:
        raise SystemExit("--merge summarises stored reports: pass it with --rescore")
    if args.rescore:
        stored = json.loads((out / "results.json").read_text())
        results = [rescore(res, out, stored["mode"]) for res in stored["results"]]
        (out / "results.json").write_text(json.dumps({"mode": stored["mode"], "results": results}, indent=1))
        for other in [Path(d) for d in args.merge.split(",") if d]:
            more = json.loads((other / "results.json").read_text())
            if more["mode"] != stored["mode"]:
                raise SystemExit(f"--merge {other}: its cases were run in mode {more['mode']!r}, --out {out}'s in "
                                 f"{stored['mode']!r}; a table holds one mode")
            clash = {r["case"] for r in results} & {r["case"] for r in more["results"]}
            if clash:
                raise SystemExit(f"--merge {other}: cases {sorted(clash)} are also in an earlier directory; "
                                 f"a case may be counted once (leave one of the directories out)")
            results += [rescore(res, other, more["mode"]) for res in more["results"]]
        note = (f"verdicts re-scored from the stored reports with the current rule "
                f"(`python scripts/validate_diagnosis.py --out {args.out} --rescore"
                + (f" --merge {args.merge}" if args.merge else "") + "`)")
        summary = summarise(results, stored["mode"], None, args, rescored=note)
        (out / "summary.md").write_text(summary)
        print(summary)
        if args.benchmarks:
            write_benchmarks(Path(args.benchmarks), stored["mode"], summary)
        return
    effects = list(EFFECTS) if args.effects == "all" else args.effects.split(",")
    strengths = [float(s) for s in args.strengths.split(",")]
    cases = []
    for scene in args.scenes.split(","):
        for k in range(args.clean):
            cases.append((scene, "none", 0.0, clean_seed(args.first_seed, k)))
        for e in effects:
            for s in strengths:
                for k in range(args.seeds):
                    cases.append((scene, e, s, args.first_seed + k + 10 * strengths.index(s)))
    names_now = {case_name(*c) for c in cases}
    earlier = []  # cases of earlier invocations into the same --out (same mode), kept in the summary
    if (out / "results.json").exists():
        stored = json.loads((out / "results.json").read_text())
        if stored.get("mode") == args.mode:
            earlier = [r for r in stored["results"] if r["case"] not in names_now]
    results = list(earlier)
    t_all = time.perf_counter()
    shared = None
    for scene, effect, mult, seed in cases:
        name = case_name(scene, effect, mult, seed)
        case = out / "cases" / name
        if not (case / "gt" / "scene.json").exists():
            eff = [f"{effect}={mult * EFFECTS[effect].default_strength:g}"] if effect != "none" else None
            synth(str(ROOT / "scenes" / f"{scene}.toml"), str(case), effects=eff, seed=seed, quiet=True, overwrite=True)
        t0 = time.perf_counter()
        kw = {}
        if args.mode == "full":
            run = out / "fits" / name
            fit_case(case, run, args.fit_iters, args.material_iters)
        else:
            if args.shared_run:
                run = Path(args.shared_run)
            else:
                run = out / "fits" / f"{scene}-shared"
                fit_case(out / "cases" / case_name(scene, "none", 0.0, clean_seed(args.first_seed)), run,
                         args.fit_iters, args.material_iters)
            if shared is None or shared.run != Path(run):
                shared = SharedRenders(run)
            kw = shared.inputs(str(case))
        t_fit = time.perf_counter() - t0
        diag = out / "diagnoses" / name
        t1 = time.perf_counter()
        rep = diagnose(run, str(case), diag, quiet=True, **kw)
        t_diag = time.perf_counter() - t1
        ranked = [r["name"] for r in rep["effects"] if r.get("supported") and r["gap_closed"] > 0]
        predicted = rep["verdict"]["effect"]
        true_row = next((r for r in rep["effects"] if r["name"] == effect), None)
        loc = localisation(diag, case, rep["gap"]["heldout_views"]) if effect != "none" else None
        share = true_effect_share(diag, case, rep) if effect != "none" and args.mode == "shared" else None
        res = {"case": name, "scene": scene, "effect": effect, "strength_multiplier": mult, "seed": seed,
               "predicted": predicted, "top2": ranked[:2] if predicted != "none" else ["none"],
               "confidence": rep["verdict"]["confidence"],
               "gap_closed_true": true_row["gap_closed"] if true_row else None,
               "gap_closed_verdict": rep["verdict"]["gap_closed"], "localisation_iou": loc,
               "gap_share_true_effect": share, "gap_share_own_capture": _own_share(rep),
               "gap_psnr": rep["gap"]["psnr"], "gap_above_floor": gap_above_floor(rep),
               "seconds_fit": t_fit, "seconds_diagnose": t_diag,
               **absorbed_stats(rep)}
        results.append(res)
        print(f"{name:34s} -> {predicted:16s} (gap closed true {res['gap_closed_true'] if res['gap_closed_true'] is not None else float('nan'):.2f}, "
              f"IoU {loc if loc is not None else float('nan'):.2f}, share of the gap: true effect "
              f"{share if share is not None else float('nan'):.2f}, against the own capture "
              f"{res['gap_share_own_capture'] if res['gap_share_own_capture'] is not None else float('nan'):.2f}; "
              f"{t_diag:.0f} s)", flush=True)
        (out / "results.json").write_text(json.dumps({"mode": args.mode, "results": results}, indent=1))
    summary = summarise(results, args.mode, time.perf_counter() - t_all, args, n_earlier=len(earlier))
    (out / "summary.md").write_text(summary)
    print(summary)
    if args.benchmarks:
        write_benchmarks(Path(args.benchmarks), args.mode, summary)


def _own_share(rep: dict) -> float | None:
    """The report's estimate of the captures' share of the gap against the run's own captures
    (``gap.own_capture.share``), read on every scored view. None for the run's own captures and
    for reports before the twenty-fifth session, whose ``share`` was read on the run's held-out
    views alone (they have no ``share_heldout``) and so speaks of another gap."""
    own = rep["gap"].get("own_capture") or {}
    return own.get("share") if "share_heldout" in own else None


def gap_above_floor(rep: dict) -> float | None:
    """The report's held-out gap above its noise floor (``heldout_l1 - floor_l1``)."""
    g = rep["gap"]
    return g["heldout_l1"] - g["floor_l1"] if g.get("heldout_l1") is not None else None


def excess_over_clean(results: list[dict]) -> dict[str, float]:
    """Full mode: per effect case, the part of its held-out gap above the floor that its
    scene's clean captures, fitted alike, do not have, ``1 - clean / case`` (the clean cases'
    mean). A fit leaves its own model error on every capture, so this is about the most an
    extension of the right effect can close; a fit that absorbed the effect leaves it near 0."""
    clean: dict[str, list[float]] = {}
    for r in results:
        if r["effect"] == "none" and r.get("gap_above_floor") is not None:
            clean.setdefault(r["scene"], []).append(r["gap_above_floor"])
    out = {}
    for r in results:
        above = r.get("gap_above_floor")
        if r["effect"] != "none" and above and above > 0 and clean.get(r["scene"]):
            out[r["case"]] = 1.0 - float(np.mean(clean[r["scene"]])) / above
    return out


def write_benchmarks(path: Path, mode: str, summary: str) -> None:
    """Put *summary* between this mode's markers in *path* (appended if absent)."""
    text = path.read_text()
    begin, end = f"<!-- validate_diagnosis:{mode}:begin -->", f"<!-- validate_diagnosis:{mode}:end -->"
    block = f"{begin}\n{summary}\n{end}"
    if begin in text and end in text:
        text = text[:text.index(begin)] + block + text[text.index(end) + len(end):]
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    path.write_text(text)


ABSORBED_STATS = (("interreflection", "albedo_correlation_with_indirect_ratio"),
                  ("tone_curve", "albedo_correlation_with_irradiance"))
"""Report-only statistics of effects a fit can absorb into the albedo (docs/diagnosis.md)."""


ABSORBED_WITH_SE = (
    ("baked_slope", "interreflection", "albedo_follows_indirect_gain", "slope",
     "the slope at which the albedo follows the model's indirect gain decides an absorbed `interreflection` "
     "(above 0.5 by 2 standard errors)"),
    ("near_baked_correlation", "near_light", "albedo_follows_near_light_gain", "correlation",
     "the partial correlation with which it follows the gain of the near light its highlights place decides "
     "an absorbed `near_light` (above 0.4 by 2 standard errors)"),
    ("tone_baked_beta", "tone_curve", "albedo_contrast_follows_irradiance", "beta",
     "the change of its contrast per unit of log irradiance, about each cell's neighbourhood, decides an "
     "absorbed `tone_curve` (below -0.03 by 2 standard errors)"),
)
"""Statistics of the fitted albedo that come with a standard error: (result key, effect,
signature statistic, its field, what it does). The key's ``_se`` is the field's standard error."""


def absorbed_stats(rep: dict) -> dict:
    """The report's statistics of absorbed effects, by name (None where a row lacks one), and
    those with a standard error (:data:`ABSORBED_WITH_SE`), each with its ``_se``."""
    rows = {r["name"]: r for r in rep["effects"]}
    out = {stat: (rows.get(eff, {}).get("signature_stats") or {}).get(stat) for eff, stat in ABSORBED_STATS}
    for key, eff, stat, field, _ in ABSORBED_WITH_SE:
        found = (rows.get(eff, {}).get("signature_stats") or {}).get(stat) or {}
        out[key], out[key + "_se"] = found.get(field), found.get(field + "_se")
    return out


def rescore(res: dict, out: Path, mode: str) -> dict:
    """A stored case result with everything its stored report and maps determine recomputed:
    the verdict (with the current rule), the true effect's gap closed, the localisation IoU,
    and in shared mode the true effect's share of the gap. Only the timings stay as stored, so
    a result written by another run into the same OUT cannot leave stale figures."""
    from invrender.diagnose.core import verdict

    diag, case = out / "diagnoses" / res["case"], out / "cases" / res["case"]
    rep = json.loads((diag / "report.json").read_text())
    effect = res["effect"]
    if mode == "shared" and effect != "none":
        res = {**res, "gap_share_true_effect": true_effect_share(diag, case, rep)}
    v = verdict(rep["effects"], DiagnoseConfig(), rep.get("scale_refit"), rep["gap"].get("own_capture"))
    ranked = [r["name"] for r in rep["effects"] if r.get("supported") and r["gap_closed"] > 0]
    true_row = next((r for r in rep["effects"] if r["name"] == effect), None)
    return {**res, "predicted": v["effect"], "top2": ranked[:2] if v["effect"] != "none" else ["none"],
            "confidence": v["confidence"], "gap_closed_verdict": v["gap_closed"],
            "gap_closed_true": true_row["gap_closed"] if true_row else None,
            "localisation_iou": localisation(diag, case, rep["gap"]["heldout_views"]) if effect != "none" else None,
            "gap_psnr": rep["gap"]["psnr"], "gap_share_own_capture": _own_share(rep),
            "gap_above_floor": gap_above_floor(rep), **absorbed_stats(rep)}


def summarise(results: list[dict], mode: str, seconds: float | None, args, rescored: str | None = None,
              n_earlier: int = 0) -> str:
    names = sorted({r["effect"] for r in results} | {r["predicted"] for r in results}, key=lambda n: (n == "none", n))
    head = f"Mode `{mode}`" + (" (one fit per scene on its clean capture: easier than fitting every case)"
                               if mode == "shared" else "") + f"; {len(results)} cases; "
    if rescored:
        head += rescored
    else:
        head += (f"{seconds / 60:.1f} min; command: `python scripts/validate_diagnosis.py "
                 f"--scenes {args.scenes} --effects {args.effects} --strengths {args.strengths} --seeds {args.seeds} "
                 + (f"--first-seed {args.first_seed} " if args.first_seed != 1 else "") + f"--clean {args.clean} --mode {mode}" + (f" --fit-iters {args.fit_iters}" if args.fit_iters else "")
                 + (f" --material-iters {args.material_iters}" if args.material_iters else "")
                 + (f" --shared-run {args.shared_run}" if args.shared_run else "") + "`")
        if n_earlier:
            head += f"; {n_earlier} of the cases are from earlier runs into `{args.out}`, not timed here"
    lines = [head, ""]
    top1 = np.mean([r["predicted"] == r["effect"] for r in results])
    top2 = np.mean([r["effect"] in r["top2"] or r["predicted"] == r["effect"] for r in results])
    lines.append(f"Top-1 accuracy {top1:.2f}, top-2 {top2:.2f}.")
    scenes = sorted({r["scene"] for r in results})
    if len(scenes) > 1:
        lines.append("")
        lines.append("Top-1 per scene: " + ", ".join(
            f"`{sc}` {np.mean([r['predicted'] == r['effect'] for r in results if r['scene'] == sc]):.2f} "
            f"({sum(r['scene'] == sc for r in results)} cases)" for sc in scenes) + ".")
    lines.append("")
    lines.append("| true \\ predicted | " + " | ".join(names) + " |")
    lines.append("|---" * (len(names) + 1) + "|")
    for t in names:
        rows = [r for r in results if r["effect"] == t]
        if not rows:
            continue
        lines.append(f"| {t} | " + " | ".join(str(sum(r["predicted"] == p for r in rows)) for p in names) + " |")
    lines.append("")
    with_share = any(r.get("gap_share_true_effect") is not None for r in results)
    with_own = any(r.get("gap_share_own_capture") is not None for r in results)
    excess = excess_over_clean(results) if mode == "full" else {}
    lines.append("| effect | cases | top-1 | localisation IoU | gap closed (true effect, held-out) |"
                 + (" true effect's share of the gap |" if with_share else "")
                 + (" the captures' share against the run's own (no ground truth) |" if with_own else "")
                 + (" the gap's excess over the clean fits' (about the most it can close) |" if excess else ""))
    lines.append("|---|---|---|---|---|" + ("---|" if with_share else "") + ("---|" if with_own else "")
                 + ("---|" if excess else ""))
    for t in names:
        rows = [r for r in results if r["effect"] == t]
        if not rows:
            continue
        loc = [r["localisation_iou"] for r in rows if r["localisation_iou"] is not None]
        gc = [r["gap_closed_true"] for r in rows if r["gap_closed_true"] is not None]
        share = [r["gap_share_true_effect"] for r in rows if r.get("gap_share_true_effect") is not None]
        own = [r["gap_share_own_capture"] for r in rows if r.get("gap_share_own_capture") is not None]
        lines.append(f"| {t} | {len(rows)} | {np.mean([r['predicted'] == t for r in rows]):.2f} | "
                     f"{np.mean(loc) if loc else float('nan'):.2f} | {np.mean(gc) if gc else float('nan'):.2f} |"
                     + (f" {np.mean(share) if share else float('nan'):.2f} |" if with_share else "")
                     + (f" {np.mean(own) if own else float('nan'):.2f} |" if with_own else "")
                     + (f" {np.mean(ex) if (ex := [excess[r['case']] for r in rows if r['case'] in excess]) else float('nan'):.2f} |"
                        if excess else ""))
    absorbed = [r for r in results if r["effect"] in ("none", "interreflection", "tone_curve", "near_light")
                and any(r.get(stat) is not None for _, stat in ABSORBED_STATS)]
    if absorbed and mode == "full":  # in shared mode every case has the same fit, so the same statistics
        lines.append("")
        lines.append("Statistics of the effects a fit absorbs into the albedo: "
                     + "; ".join(what for *_, what in ABSORBED_WITH_SE)
                     + "; the other correlations are reported only:")
        lines.append("")
        lines.append("| case | " + " | ".join(f"{stat} {field} ({eff})" for _, eff, stat, field, _ in ABSORBED_WITH_SE)
                     + " | " + " | ".join(f"{stat} ({eff})" for eff, stat in ABSORBED_STATS) + " |")
        lines.append("|---" * (len(ABSORBED_STATS) + len(ABSORBED_WITH_SE) + 1) + "|")
        for r in sorted(absorbed, key=lambda r: (r["effect"], r["case"])):
            with_se = [f"{r[key]:+.2f} ± {r[key + '_se']:.2f}" if r.get(key + "_se") is not None else "–"
                       for key, *_ in ABSORBED_WITH_SE]
            lines.append(f"| {r['case']} | " + " | ".join(with_se) + " | " + " | ".join(
                f"{r[stat]:+.2f}" if r.get(stat) is not None else "–" for _, stat in ABSORBED_STATS) + " |")
    lines.append("")
    lines.append(f"Mean diagnosis time {np.mean([r['seconds_diagnose'] for r in results]):.0f} s per case.")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
