"""The recipe's report: per row and target domain the metrics' mean and std over seeds, the
constant-motion baseline, the pseudo-labels against the pool's hidden ground truth, and the
effects (student vs teacher, filter vs no filter, each auxiliary task) in plain words.

An effect is the paired difference B - A of the effect metric over the seeds (the same seed
shares its teacher and pseudo-labels, so the pairing removes the teacher's luck): with its
mean d and standard error s = std / sqrt(n) over n seeds, it is **there** when |d| > 2 s and d
helps (lower is better), **there, the other way** when |d| > 2 s and d hurts, else **within
noise**; with one seed it is only reported (no spread to judge it by).

>>> effect_verdict([1.0, 1.2, 0.9], [0.5, 0.6, 0.4])["verdict"]
'there'
>>> effect_verdict([1.0, 0.5, 0.9], [0.9, 0.7, 0.8])["verdict"]
'within noise'
"""

from __future__ import annotations

import math

import numpy as np

from ..eval.pairs import entropy_ranking
from ..fileio import read_json, write_json_atomic, write_text_atomic
from .recipe_config import model_tag, real_frames

METRICS = (("t_rel", "t_rel (%)", 2), ("r_rel", "r_rel (deg/100 m)", 2), ("ate", "ATE (m)", 2),
           ("scale_error", "scale error", 3), ("trans_err", "per-pair trans. err (m)", 3),
           ("step_err", "step-length error (fraction of the distance)", 3), ("yaw_err", "per-pair yaw err (deg)", 3))

COMPARISONS = (
    ("student vs teacher", "teacher", "student"),
    ("more source training vs teacher", "teacher", "source_only"),
    ("pseudo-labels vs more source training", "source_only", "student"),
    ("filter vs no filter", "student_no_filter", "student"),
    ("audio vs no audio", "student", "student_audio"),
    ("strong audio term vs no audio", "student", "student_audio_strong"),
    ("seg vs no seg", "student", "student_seg"),
    ("flow vs no flow", "student", "student_flow"),
    ("depth vs no depth", "student", "student_depth"),
    ("all auxiliary tasks vs none", "student", "student_all"),
)


def mean_std(values: list[float | None]) -> dict:
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    if not v:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(np.mean(v)), "std": float(np.std(v, ddof=1)) if len(v) > 1 else None, "n": len(v)}


def effect_verdict(a: list[float], b: list[float]) -> dict:
    """The paired effect of B against A (lower is better; module docstring)."""
    d = np.asarray(b, float) - np.asarray(a, float)
    n = len(d)
    rel = float(np.mean(d) / np.mean(a)) if n and np.mean(a) else None
    if n < 2:
        return {"diff": float(d.mean()) if n else None, "std": None, "n": n, "relative": rel,
                "verdict": "one seed: no spread to judge by"}
    se = float(np.std(d, ddof=1) / math.sqrt(n))
    mean = float(d.mean())
    verdict = "within noise" if abs(mean) <= 2 * se else ("there" if mean < 0 else "there, the other way")
    return {"diff": mean, "std": float(np.std(d, ddof=1)), "n": n, "relative": rel, "verdict": verdict}


def score(gts: dict[str, np.ndarray], preds: dict[str, np.ndarray]) -> dict:
    """t_rel, r_rel, ATE, scale error (no alignment: metric scale) and per-pair errors."""
    from ..eval import evaluate
    from ..eval.pairs import pair_errors
    from ..geometry import relative_poses

    m = evaluate(gts, preds, align="none", protocol="xvo")["mean"]
    g = np.concatenate([relative_poses(v) for v in gts.values()])
    p = np.concatenate([relative_poses(preds[k]) for k in gts])
    return {**{k: m.get(k) for k in ("t_rel", "r_rel", "ate", "scale_error", "length_m")}, **pair_errors(p, g)}


def constant_baseline(cfg, paths) -> dict:
    """Per target: the constant-motion baseline (the source's mean step for every pair)."""
    from ..eval.pairs import constant_prediction
    from ..geometry import integrate_relative, relative_poses
    from ..layout import list_sequences, read_sequence

    src = paths.domain("source")
    train_rel = np.concatenate([relative_poses(read_sequence(src, s).poses) for s in list_sequences(src)])
    out = {}
    gts_by_target = {}
    for t in cfg.targets:
        root = paths.domain(t)
        gts_by_target[t] = {s: read_sequence(root, s).poses for s in list_sequences(root)}
    for name in cfg.real:
        data = real_frames(cfg, name)
        if data is not None:
            gts_by_target[name] = {name: data[1]}
    for t, gts in gts_by_target.items():
        preds = {s: integrate_relative(constant_prediction(train_rel, len(g) - 1)) for s, g in gts.items()}
        out[t] = score(gts, preds)
    return out


def _real_pool_table(evals: dict) -> dict[str, dict[str, dict]]:
    """tag -> real pool video -> each speed figure's mean and std over the seeds."""
    out: dict[str, dict[str, dict]] = {}
    for tag, per_seed in evals.items():
        videos = sorted({v for e in per_seed.values() for v in e.get("real_pool", {})})
        out[tag] = {v: {key: mean_std([e.get("real_pool", {}).get(v, {}).get(key) for e in per_seed.values()])
                        for key in ("median", "max_jump", "backwards")} for v in videos}
    return {t: v for t, v in out.items() if v}


def _real_pool_lines(r: dict) -> list[str]:
    """The report's table of the real pool videos' speeds (median m/s, largest jump, backward share)."""
    pool = r.get("real_pool") or {}
    if not pool:
        return []
    videos = sorted({v for per in pool.values() for v in per})
    lines = ["## The real pool videos: speed read (m/s)", "",
             "No ground truth: the plausibility of each row's reading, the median speed over the video and in "
             "brackets the largest jump between consecutive pairs (means over the seeds). The students trained on "
             "these videos' pseudo-labels, so this is not a held-out figure.", "",
             "| row | " + " | ".join(videos) + " |", "|---|" + "---|" * len(videos)]
    for tag, per in pool.items():
        cells = [f"{_fmt(per[v]['median']['mean'], 1)} ({_fmt(per[v]['max_jump']['mean'], 1)})" if v in per else "-"
                 for v in videos]
        lines.append(f"| {tag} | " + " | ".join(cells) + " |")
    return lines + [""]


def _fmt(v, nd: int) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def _cell(ms: dict, nd: int) -> str:
    if ms["mean"] is None:
        return "-"
    return _fmt(ms["mean"], nd) + ("" if ms["std"] is None else f" ± {_fmt(ms['std'], nd)}")


def _collect_evals(cfg, paths, rows: list[str]) -> dict[str, dict[int, dict]]:
    """tag -> seed -> the evaluation record of every row (and round) that has one."""
    tags = [(model_tag(r, 1), r, 1) for r in rows]
    for rnd in range(2, cfg.rounds + 1):
        tags += [(model_tag(r, rnd), r, rnd) for r in cfg.rows_of_round(rnd, [r for r in rows if r != "teacher"])]
    evals: dict[str, dict[int, dict]] = {}
    for tag, row, rnd in tags:
        for k in range(cfg.seeds):
            f = paths.eval(row, rnd, k)
            if f.is_file():
                evals.setdefault(tag, {})[k] = read_json(f, "recipe evaluation", expect=dict)
    return evals


def _label_checks(cfg, paths) -> tuple[dict[str, dict], dict[str, dict], dict[str, float]]:
    """Every pseudo-labelling round against the pool's hidden ground truth: (figures by name,
    the check arrays by name, the filter threshold by name)."""
    from ..fisher import TAU_U

    labels: dict[str, dict] = {}
    checks: dict[str, dict] = {}
    thresholds: dict[str, float] = {}
    for rnd in range(1, cfg.rounds + 1):
        for k in range(cfg.seeds):
            f = paths.labels(rnd, k) / "check.npz"
            summ = paths.labels(rnd, k) / "filter" / "pseudo" / "summary.json"
            if not f.is_file() or not summ.is_file():
                continue
            with np.load(f) as z:
                c = {key: z[key] for key in z.files}
            s = read_json(summ, "pseudo-label summary", expect=dict)
            name = f"r{rnd}/s{k}"
            keep, keep_tau = c["keep"].astype(bool), c["keep_tau"].astype(bool)
            h = c["entropy"]
            counts, edges = np.histogram(h, bins=20)

            def err(mask, key, c=c):
                return float(np.mean(c[key][mask])) if mask.any() else None

            ranking = entropy_ranking(h, c["trans_err"], c["rot_err"])
            score_key = FILTER_SCORES.get(s["rule"], "entropy")
            by_score = entropy_ranking(c[score_key], c["trans_err"], c["rot_err"]) if score_key in c else ranking
            marker = paths.marker(f"label:r{rnd}:s{k}")
            real = read_json(marker, "step marker", expect=dict) if marker.is_file() else {}
            labels[name] = {
                "round": rnd, "seed": k, "pairs": int(len(h)), "rule": s["rule"], "threshold": s["threshold"],
                "kept_fraction": float(keep.mean()), "kept_fraction_tau_u": float(keep_tau.mean()),
                "tau_u": TAU_U if cfg.filter.tau is None else cfg.filter.tau,
                "trans_err_all": err(np.ones_like(keep), "trans_err"), "trans_err_kept": err(keep, "trans_err"),
                "trans_err_dropped": err(~keep, "trans_err"),
                "rot_err_all": err(np.ones_like(keep), "rot_err"), "rot_err_kept": err(keep, "rot_err"),
                "rot_err_dropped": err(~keep, "rot_err"),
                "spearman_entropy_trans_err": ranking["spearman_trans"],
                "spearman_entropy_rot_err": ranking["spearman_rot"],
                "entropy_histogram": {"counts": counts.tolist(), "edges": edges.tolist()},
                "gt_step_mean": float(np.mean(c["gt_step"])),
                "filter_score": score_key, "spearman_filter_trans_err": by_score["spearman_trans"],
                "real_pairs": int(real.get("real_pairs", 0)), "real_kept": int(real.get("real_kept", 0)),
            }
            checks[name] = c
            if not s.get("per_sequence"):  # a cut per sequence has no one threshold to draw
                thresholds[name] = float(s["threshold"])
    return labels, checks, thresholds


def _effects(evals: dict, domains: list[str], metric: str, cfg) -> list[dict]:
    """Every comparison of :data:`COMPARISONS` (and each further round against the one before)
    whose two rows were evaluated, per domain, paired over seeds."""
    effects = []
    rounds = [(f"round {r} vs round {r - 1}", model_tag(cfg.next_teacher, r - 1), model_tag(cfg.next_teacher, r))
              for r in range(2, cfg.rounds + 1)]
    for what, a, b in (*COMPARISONS, *rounds):
        if a not in evals or b not in evals:
            continue
        seeds = sorted(set(evals[a]) & set(evals[b]))
        for d in domains:
            va = [evals[a][k]["targets"].get(d, {}).get(metric) for k in seeds]
            vb = [evals[b][k]["targets"].get(d, {}).get(metric) for k in seeds]
            pairs = [(x, y) for x, y in zip(va, vb, strict=True) if x is not None and y is not None]
            if not pairs:
                continue
            e = effect_verdict([p[0] for p in pairs], [p[1] for p in pairs])
            effects.append({"effect": what, "a": a, "b": b, "domain": d, "metric": metric, **e})
    return effects


def _home_verdict(cfg, table: dict, baseline: dict, metric: str) -> dict | None:
    """The teacher against constant motion on its home domain (None without one)."""
    if not (cfg.home and "teacher" in table and cfg.home in baseline):
        return None
    tm, bm = table["teacher"][cfg.home], baseline[cfg.home]
    return {"domain": cfg.home, "metric": metric, "teacher": tm[metric]["mean"], "constant": bm.get(metric),
            "teacher_trans_err": tm["trans_err"]["mean"], "constant_trans_err": bm.get("trans_err"),
            "beats_constant": (tm[metric]["mean"] is not None and bm.get(metric) is not None
                               and tm[metric]["mean"] < bm[metric])}


def _figures(out, table: dict, baseline: dict, domains: list[str], checks: dict, thresholds: dict,
             score: str) -> dict[str, str]:
    from .plots import plot_pseudo_label_check, plot_recipe_rows

    figs = {}
    fig_dir = out / "figures"
    if checks:
        figs["pseudo_labels"] = str(plot_pseudo_label_check(checks, thresholds, fig_dir / "pseudo_labels.png", score)
                                    .relative_to(out))
    for key, label, _ in METRICS:
        if key in ("ate", "t_rel", "trans_err") and table:
            sub = {tag: {d: v[key] for d, v in per.items()} for tag, per in table.items()}
            if any(v["mean"] is not None for per in sub.values() for v in per.values()):
                figs[key] = str(plot_recipe_rows(sub, key, label, {d: baseline.get(d, {}).get(key) for d in domains},
                                                 fig_dir / f"rows_{key}.png").relative_to(out))
    return figs


def write_report(cfg, paths, rows: list[str] | None = None) -> dict:
    """Collect every eval and label check of ``paths.out``; write report.json, report.md, figures/."""
    from ..config import to_dict

    out = paths.out
    evals = _collect_evals(cfg, paths, rows or list(cfg.rows))
    absent = {}
    for per_seed in evals.values():
        for e in per_seed.values():
            absent.update(e.get("absent", {}))
    domains = [d for d in list(cfg.targets) + list(cfg.real) if d not in absent]
    baseline = constant_baseline(cfg, paths)
    table: dict[str, dict[str, dict]] = {}
    for tag, per_seed in evals.items():
        table[tag] = {}
        for d in domains:
            table[tag][d] = {key: mean_std([per_seed[k]["targets"].get(d, {}).get(key) for k in sorted(per_seed)])
                             for key, _, _ in METRICS}
            table[tag][d]["seeds"] = sorted(per_seed)
    labels, checks, thresholds = _label_checks(cfg, paths)
    effects = _effects(evals, domains, cfg.effect_metric, cfg)
    marker = paths.marker("ingest:pool")
    ingest = read_json(marker, "step marker", expect=dict) if marker.is_file() else None
    report = {"name": cfg.name, "seeds": cfg.seeds, "rows": list(table), "domains": domains, "absent": absent,
              "table": table, "real_pool": _real_pool_table(evals), "ingest": ingest, "constant": {d: baseline[d] for d in domains if d in baseline},
              "pseudo_labels": labels, "effects": effects, "home": _home_verdict(cfg, table, baseline, cfg.effect_metric),
              "figures": _figures(out, table, baseline, domains, checks, thresholds, FILTER_SCORES.get(cfg.filter.rule, "entropy")), "config": to_dict(cfg)}
    write_json_atomic(out / "report.json", report)
    write_text_atomic(out / "report.md", markdown(report))
    return {"report": str(out / "report.md"), "rows": len(table), "effects": len(effects)}


FILTER_SCORES = {"sigma-fraction": "sigma_t", "consistency-fraction": "fb_t"}
"""The ``check.npz`` column a filter rule ranks by (the entropy for the others)."""


def _pseudo_label_lines(r: dict) -> list[str]:
    """The report's section on the pseudo-labels against the pool's hidden ground truth."""
    lines = ["## Pseudo-labels against the pool's hidden ground truth", "",
             "| teacher | pairs | rule | threshold | kept | kept at tau_u | trans. err all / kept / dropped (m) | "
             "rot. err all / kept / dropped (deg) | Spearman(H, trans. err) | Spearman(H, rot. err) | "
             "Spearman(filter score, trans. err) | real pairs kept |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, p in r["pseudo_labels"].items():
        lines.append(
            f"| {name} | {p['pairs']} | {p['rule']} | {p['threshold']:.3f} | {100 * p['kept_fraction']:.1f} % | "
            f"{100 * p['kept_fraction_tau_u']:.1f} % | {_fmt(p['trans_err_all'], 3)} / {_fmt(p['trans_err_kept'], 3)}"
            f" / {_fmt(p['trans_err_dropped'], 3)} | {_fmt(p['rot_err_all'], 4)} / {_fmt(p['rot_err_kept'], 4)} / "
            f"{_fmt(p['rot_err_dropped'], 4)} | {_fmt(p['spearman_entropy_trans_err'], 2)} | "
            f"{_fmt(p['spearman_entropy_rot_err'], 2)} | {_fmt(p.get('spearman_filter_trans_err'), 2)} "
            f"({p.get('filter_score', 'entropy')}) | "
            + (f"{p['real_kept']} of {p['real_pairs']} |" if p.get("real_pairs") else "- |"))
    lines += ["", "The filter is worth having only where its score ranks the error: a positive Spearman "
              "correlation and a lower error of the kept pairs than of the dropped ones. The errors are those of "
              "the pool's rendered drives; its real videos have no ground truth.", ""]
    if "pseudo_labels" in r["figures"]:
        lines += [f"![pseudo-labels]({r['figures']['pseudo_labels']})", ""]
    return lines


def markdown(r: dict) -> str:
    cfg = r["config"]
    lines = [f"# XVO recipe: {r['name']}", "",
             f"Seeds: {r['seeds']} (cells: mean ± std over the seeds that finished). Metrics with no alignment "
             "(metric scale). Source (labelled): "
             f"`{cfg['source']['preset']}` preset; pool (unlabelled, poses hidden): `{cfg['pool']['preset']}` preset; "
             f"targets never trained on: {', '.join(f'`{d}`' for d in r['domains'])}. "
             "The synthetic world's exact masks, flow and depth stand in for the paper's pretrained labellers "
             "(the seg, flow and depth rows); the audio is the world's engine and road sound.", ""]
    if cfg.get("teacher_model"):
        lines += [f"Teacher: `{cfg['teacher_model']}` (`default`: the model the package ships), the same for every "
                  "seed; the seeds differ in their students' training only.", ""]
    ingest = r.get("ingest") or {}
    if ingest.get("sequences"):
        silent = ingest.get("silent_audio", [])
        lines += [f"Real videos in the pool: {len(ingest['sequences'])} ({sum(ingest.get('frames', {}).values())} "
                  f"frames), their audio real except where digitally silent"
                  + (f" ({', '.join(f'`{v}`' for v in silent)}: the audio task skips them)" if silent else "")
                  + ".", ""]
    if r["absent"]:
        lines += ["Left out (data absent): " + "; ".join(f"{k} ({v})" for k, v in r["absent"].items()), ""]
    for key, label, nd in METRICS:
        lines += [f"## {label}", "", "| row | " + " | ".join(r["domains"]) + " |",
                  "|---|" + "---|" * len(r["domains"])]
        for tag, per in r["table"].items():
            lines.append(f"| {tag} | " + " | ".join(_cell(per[d][key], nd) for d in r["domains"]) + " |")
        lines.append("| constant motion | " + " | ".join(_fmt(r["constant"].get(d, {}).get(key), nd)
                                                       for d in r["domains"]) + " |")
        lines.append("")
        if key in r["figures"]:
            lines += [f"![{label}]({r['figures'][key]})", ""]
    lines += _real_pool_lines(r)
    lines += _pseudo_label_lines(r)
    lines += ["## Effects", "",
              f"Paired over seeds, metric `{r['effects'][0]['metric'] if r['effects'] else cfg['effect_metric']}` "
              "(lower is better): diff = B - A, mean ± std over seeds; **there** when |mean| > 2 std / sqrt(n) "
              "and B is better, **there, the other way** when B is worse, else **within noise**.", "",
              "| effect (A -> B) | domain | A | B | diff (B - A) | relative | verdict |", "|---|---|---|---|---|---|---|"]
    for e in r["effects"]:
        a = r["table"][e["a"]][e["domain"]][e["metric"]]["mean"]
        b = r["table"][e["b"]][e["domain"]][e["metric"]]["mean"]
        diff = _fmt(e["diff"], 3) + ("" if e["std"] is None else f" ± {_fmt(e['std'], 3)}")
        rel = "-" if e["relative"] is None else f"{100 * e['relative']:+.1f} %"
        lines.append(f"| {e['effect']} ({e['a']} -> {e['b']}) | {e['domain']} | {_fmt(a, 3)} | {_fmt(b, 3)} | "
                     f"{diff} | {rel} | {e['verdict']} |")
    lines.append("")
    for e in r["effects"]:
        sd = "" if e["std"] is None else f" ± {_fmt(e['std'], 3)}"
        lines.append(f"- {e['effect']} on {e['domain']}: {e['verdict']} ({e['metric']} {_fmt(e['diff'], 3)}{sd}, "
                     f"n = {e['n']}).")
    if r["home"]:
        h = r["home"]
        lines += ["", f"Teacher on its own domain ({h['domain']}): {h['metric']} {_fmt(h['teacher'], 3)} against "
                  f"{_fmt(h['constant'], 3)} for constant motion; per-pair translation error "
                  f"{_fmt(h['teacher_trans_err'], 3)} m against {_fmt(h['constant_trans_err'], 3)} m: "
                  f"{'beats' if h['beats_constant'] else 'does NOT beat'} the constant-motion baseline."]
    lines += ["", "Everything above, with every seed's figures: `report.json`; the runs: `runs/`; the "
              "evaluations: `eval/`.", ""]
    return "\n".join(lines)
