"""The six-case report's Markdown: one builder per section, from a results document
(:func:`.run.run_cases`) and its final designs re-run (:func:`.run.final_designs`)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..analysis.cases import MARGIN_UNITS, MARGINS
from ..optimize.acldt import met_finals
from ..optimize.trace import trace_table

#: the report's two ACLDT runs (acldt_opt.report.run.ACLDT_RUNS): the study's tool and the project's extension
ACLDT_KEYS = ("acldt", "acldt-every")
EVERY = "acldt-every"

STUDY_IMPROVEMENT = (26.0, 52.0)  # published Max α improvements, % (spec §6)
STUDY_ALTERNATIVE = (6.0, 13.0)  # alternative vs conventional load relief, %


def num(v: float | None, fmt: str = "{:.4f}") -> str:
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else fmt.format(v)


def _pct(a: float | None, b: float | None) -> float | None:
    """How much lower b is than a, in % of a."""
    if a is None or b is None or a == 0:
        return None
    return 100.0 * (a - b) / a


def _first_below(run: Mapping[str, Any], z: float | None) -> int | None:
    """Transient runs spent at the first iterate meeting every constraint with Max α below z."""
    if z is None:
        return None
    for row in run["history"]:
        v = row["max_alpha_deg"]
        if v is not None and v < z and row["constraints_met"] == len(row["margins"]):
            return int(row["evaluations"]["transient"])
    return None


def method_name(method: str) -> str:
    """A run as the report names it: ``ACLDT`` (as the study ran it), ``ACLDT every basis (project's)``
    (the project's extension), ``SQP``, ``SLSQP``."""
    return "ACLDT every basis (project's)" if method == EVERY else method.upper()


def _acldt_keys(cases: Mapping[int, Mapping[str, Any]]) -> list[str]:
    """The ACLDT runs present in the report, the study's first."""
    return [k for k in ACLDT_KEYS if any(k in runs for runs in cases.values())]


def _major_loops(run: Mapping[str, Any]) -> int:
    """Major loops of an ACLDT run (of the chosen run for the every-basis search)."""
    search = run.get("search")
    if isinstance(search, Mapping) and "major_loops" in search:
        return int(search["major_loops"])
    return len(run["history"]) - 1


def _modern_settings(results: Mapping[str, Any]) -> str:
    o = results.get("modern_options") or {}
    parts = []
    if o.get("feasibility") == "auto":
        parts.append("the feasibility phase first where the start violates a constraint")
    if "rtol" in o:
        parts.append("iterated until it stalls" if o["rtol"] == 0 else f"stopped at its {100 * o['rtol']:g} % rule")
    return f" ({', '.join(parts)})" if parts else ""


def _md_header(results: Mapping[str, Any], modern: str, png_name: str) -> list[str]:
    """Title, the run's settings and the plot."""
    L: list[str] = []
    L.append("# ACLDT and a modern optimiser on the six published cases")
    L.append("")
    L.append(
        f"Vehicle `{results['vehicle']}`; transient with IMU noise {'on' if results['noise'] else 'off'} "
        f"(seed {results['seed']}); every optimisation starts from the study's published initial point. "
        "Methods: ACLDT as the study ran it (its tool, spec §5: one run from the study's basis rule, the "
        "best-conditioned basis with the load-relief gains outside; `ACLDT`), the project's extension of it "
        "(one ACLDT run from every admissible initial basis, the best final kept: not the study's tool; "
        f"`{method_name(EVERY)}`) and {method_name(modern)}{_modern_settings(results)} (docs/optimizer.md, "
        "\"ACLDT as the study ran it\" and \"The global step\"). "
        "Max α in degrees; margins in dB and degrees; published values in parentheses."
    )
    L.append("")
    L.append(f"![Max alpha per case and convergence]({png_name})")
    L.append("")
    L.append(
        "Top: Max α of the published designs and of every run's final design, the finals re-run on the "
        "same evaluator. Below: Max α over the transient runs spent, one point per iterate; "
        f"{method_name(modern)}'s iterates show its noise-free model's Max α, the stars its final design "
        "on the evaluator; the every-basis search's iterates are its chosen start's (counted from that run's "
        "own start), its star at the transient runs of the whole search. Each case's margin histories, "
        "final Bode plots and time histories follow at the end."
    )
    L.append("")

    return L


def _md_six_cases(cases: dict[int, dict[str, dict]]) -> list[str]:
    """The six-case table with every margin and the constraints."""
    L: list[str] = []
    L.append("## Six cases")
    L.append("")
    L.append(
        "| case | filter, load relief, Q | method | initial Max α (published) | final Max α (published) "
        "| improvement % (published) | met | GML | PMR | GMH | PMB | GMB | evaluations freq / transient "
        "| wall s |"
    )
    L.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for n in sorted(cases):
        for method, r in cases[n].items():
            pub = r["published"]
            pi = pub["initial"]["max_alpha_deg"]
            pf = pub.get("final", {}).get("max_alpha_deg")
            zi, zf = r["initial"]["max_alpha_deg"], r["final"]["max_alpha_deg"]
            met = r["final"]["constraints_met"]
            ms = r["final"]["margins"]
            cells = []
            for m in MARGINS:
                v = ms.get(m)
                txt = num(v, "{:.2f}")
                if m in met and not met[m]:
                    txt += " ✗"
                cells.append(txt)
            L.append(
                f"| {n} | {'1st' if r['filter_order'] == 1 else '4th'}, {r['load_relief']}, {r['q_psf']:g} "
                f"| {method_name(method)} | {num(zi)} ({num(pi)}) | {num(zf)} ({num(pf)}) "
                f"| {num(_pct(zi, zf), '{:.1f}')} ({num(_pct(pi, pf), '{:.1f}')}) "
                f"| {sum(met.values())}/{len(met)} | "
                + " | ".join(cells)
                + f" | {r['evaluations']['frequency']} / {r['evaluations']['transient']} "
                + f"| {r['wall_s']:.1f} |"
            )
    L.append("")
    L.append(
        "Constraints (value ± error range, spec §6): cases 1–2 GML 6.05, PMR 30.05, GMH −6.05, PMB 65.05 "
        "(± 0.05; no GMB); cases 3–4 6.10, 30.10, −6.10, 80.00, −11.80 (± .10 .10 .10 .30 .30); cases "
        "5–6 5.75, 27.05, −5.75, 80.05, −11.75 (± .10 .10 .10 .10 .25). ✗ marks a margin not met."
    )
    L.append("")

    return L


def _improvement(run: Mapping[str, Any]) -> float | None:
    return _pct(run["initial"]["max_alpha_deg"], run["final"]["max_alpha_deg"])


def _points(a: float | None, b: float | None) -> str:
    return "–" if a is None or b is None else f"{a - b:+.1f}"


def _md_study_faithful_extension(cases: dict[int, dict[str, dict]]) -> list[str]:
    """Per case: the study's published final, ACLDT as the study ran it and the project's every-basis
    search, side by side (Max α, improvement, major loops)."""
    if not any("acldt" in runs or EVERY in runs for runs in cases.values()):
        return []
    L = ["## ACLDT as the study ran it, beside the study and the every-basis search", ""]
    L.append(
        "The study ran its tool once per case from an initial basis chosen by engineering judgement (spec §5: "
        "the load-relief gains outside the basis). `ACLDT` is that: one run from the study's basis rule as this "
        "project writes it down (the best-conditioned basis without KV_LR and KD_LR at the first linearisation; "
        "docs/optimizer.md, \"ACLDT as the study ran it\"). The every-basis search is **the project's "
        "extension, not the study's tool**: the same run from every admissible initial basis (15 or 21), the "
        "best final kept. Improvement: Max α from the initial to the final design, % of the initial (the "
        "study's: its published initial and final; ours: the published initial flown on this vehicle); "
        "\"vs study\": points of improvement above the study's. The study does not publish its major-loop "
        "counts."
    )
    L.append("")
    L.append("| case | study: initial → final | study improvement % | ACLDT final | improvement % | vs study "
             "| major loops | constraints met | transient runs | every basis (project's): final | improvement % "
             "| vs study | major loops (winning run) | bases (winner) | transient runs (search) |")
    L.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for n in sorted(cases):
        runs = cases[n]
        first = next(iter(runs.values()))
        pub = first["published"]
        pi, pf = pub["initial"]["max_alpha_deg"], pub.get("final", {}).get("max_alpha_deg")
        ps = _pct(pi, pf)
        cells = [f"{n}", f"{num(pi)} → {num(pf)}", num(ps, "{:.1f}")]
        a = runs.get("acldt")
        if a:
            ia = _improvement(a)
            met = a["final"]["constraints_met"]
            cells += [num(a["final"]["max_alpha_deg"]), num(ia, "{:.1f}"), _points(ia, ps), str(_major_loops(a)),
                      f"{sum(met.values())}/{len(met)}", str(a["evaluations"]["transient"])]
        else:
            cells += ["–"] * 6
        e = runs.get(EVERY)
        if e:
            ie = _improvement(e)
            starts = e.get("basis_starts") or []
            k = e.get("chosen_basis_start")
            cells += [num(e["final"]["max_alpha_deg"]), num(ie, "{:.1f}"), _points(ie, ps), str(_major_loops(e)),
                      f"{len(starts)} ({k})" if starts else "–", str(e["evaluations"]["transient"])]
        else:
            cells += ["–"] * 6
        L.append("| " + " | ".join(cells) + " |")
    L.append("")
    return L


def _md_modern_vs_acldt(cases: dict[int, dict[str, dict]], modern: str) -> list[str]:
    """The modern method against ACLDT, case by case."""
    L: list[str] = []
    mod = method_name(modern)
    L.append(f"## {mod} against ACLDT")
    L.append("")
    L.append(
        f"| case | ACLDT run | ACLDT final | {mod} final | {mod} lower by % | ACLDT transient / frequency runs "
        f"| {mod} transient / frequency runs | {mod} transient runs to pass ACLDT's final "
        f"| ACLDT wall s | {mod} wall s |"
    )
    L.append("|---|---|---|---|---|---|---|---|---|---|")
    for n in sorted(cases):
        for key in ACLDT_KEYS:
            a, b = cases[n].get(key), cases[n].get(modern)
            if not (a and b):
                continue
            za, zb = a["final"]["max_alpha_deg"], b["final"]["max_alpha_deg"]
            ea, eb = a["evaluations"], b["evaluations"]
            passed = _first_below(b, za)
            L.append(
                f"| {n} | {method_name(key)} | {num(za)} | {num(zb)} | {num(_pct(za, zb), '{:+.1f}')} | "
                f"{ea['transient']} / {ea['frequency']} | {eb['transient']} / {eb['frequency']} "
                f"| {'–' if passed is None else passed} "
                f"| {a['wall_s']:.1f} | {b['wall_s']:.1f} |"
            )
    L.append("")
    L.append(
        f'"To pass ACLDT\'s final": the transient runs {mod} had spent at its first iterate that met '
        "every constraint with a lower Max α than ACLDT's final design (the SQP iterates' Max α is its "
        "noise-free model's; the final designs are judged on the evaluator)."
    )
    L.append("")

    return L


def _md_alternative(cases: dict[int, dict[str, dict]]) -> list[str]:
    """Alternative against conventional load relief, per pair and method."""
    L: list[str] = []
    L.append("## Alternative against conventional load relief")
    L.append("")
    L.append(
        "| pair (conventional, alternative) | method | conventional final | alternative final "
        "| alternative lower by % | published |"
    )
    L.append("|---|---|---|---|---|---|")
    for c, alt in ((1, 2), (3, 4), (5, 6)):
        if c not in cases or alt not in cases:
            continue
        for method in cases[c]:
            if method not in cases[alt]:
                continue
            zc, za = cases[c][method]["final"]["max_alpha_deg"], cases[alt][method]["final"]["max_alpha_deg"]
            pc = cases[c][method]["published"].get("final", {}).get("max_alpha_deg")
            pa = cases[alt][method]["published"].get("final", {}).get("max_alpha_deg")
            pub = (
                f"{num(pc)} → {num(pa)} ({num(_pct(pc, pa), '{:+.1f}')} %)"
                if pc and pa
                else "no published finals"
            )
            L.append(
                f"| {c}, {alt} | {method_name(method)} | {num(zc)} | {num(za)} | "
                f"{num(_pct(zc, za), '{:+.1f}')} | {pub} |"
            )
    L.append("")
    L.append(
        f"The study found the alternative load relief {STUDY_ALTERNATIVE[0]:g}–{STUDY_ALTERNATIVE[1]:g} % "
        "better than the conventional."
    )
    L.append("")

    return L


def _md_weighting(cases: dict[int, dict[str, dict]]) -> list[str]:
    """The weighting factor R and load-relief gain K_LR of every final design."""
    L: list[str] = []
    L.append("## Weighting factor R and load-relief gain K_LR")
    L.append("")
    L.append(
        "R = F(l_cp+l_cg)T·KV_LR / (F(l_cp+l_cg)T·KV_LR − M·l_cp·KD_LR) and K_LR = KV_LR/k_v + KD_LR/k_d "
        "(spec §2, the vehicle's F, M, l_cg, l_cp, N_α and T; KD_LR in the project's sign convention). "
        "Conventional load relief has R = 1."
    )
    L.append("")
    L.append("| case | design | KV_LR | KD_LR | R | K_LR | published R |")
    L.append("|---|---|---|---|---|---|---|")
    for n in sorted(cases):
        first = next(iter(cases[n].values()))
        pubf = first["published"].get("final")
        if pubf:
            L.append(
                f"| {n} | published final | {pubf['params']['kv_lr']:.4g} | {pubf['params']['kd_lr']:.4g} "
                f"| {num(pubf['R'], '{:.3f}')} | {num(pubf['K_LR'], '{:.3f}')} "
                f"| {num(pubf['R_published'], '{:.3f}')} |"
            )
        for method, r in cases[n].items():
            p = r["final"]["params"]
            L.append(
                f"| {n} | {method_name(method)} final | {p['kv_lr']:.4g} | {p.get('kd_lr', 0.0):.4g} "
                f"| {num(r['final']['R'], '{:.3f}')} | {num(r['final']['K_LR'], '{:.3f}')} | |"
            )
    L.append("")

    return L


def _md_targets(cases: dict[int, dict[str, dict]], modern: str) -> list[str]:
    """The issue's targets, each with its verdict."""
    L: list[str] = []
    all_met = [(n, k) for n in sorted(cases) for k, r in cases[n].items() if not r["final"]["all_constraints_met"]]
    L.append("## Targets")
    L.append("")
    L.append(
        "- Every final design meets all its constraints (spec rule): "
        + (
            "**yes**"
            if not all_met
            else "**no** — " + ", ".join(f"case {n} {method_name(k)}" for n, k in all_met)
        )
    )
    for key in _acldt_keys(cases):
        name = method_name(key)
        acl = [cases[n][key] for n in sorted(cases) if key in cases[n]]
        imps = [_pct(r["initial"]["max_alpha_deg"], r["final"]["max_alpha_deg"]) for r in acl]
        imps_ok = [i for i in imps if i is not None]
        if imps_ok:
            below = [r["case"] for r, i in zip(acl, imps) if i is None or i < STUDY_IMPROVEMENT[0]]
            L.append(
                f"- {name} improves Max α by at least the study's "
                f"{STUDY_IMPROVEMENT[0]:g}–{STUDY_IMPROVEMENT[1]:g} %: "
                f"improvements {min(imps_ok):.1f}–{max(imps_ok):.1f} % — "
                + ("**yes**" if not below else f"**no** on case(s) {', '.join(map(str, below))}")
            )
        L += _md_issue_targets(cases, key)
    for key in _acldt_keys(cases):
        lower, fewer_t, fewer_f, both, passes, n_pairs = _comparison(cases, modern, key)
        if not n_pairs:
            continue
        L.append(
            f"- {method_name(modern)} lower Max α than {method_name(key)} on at least four of six cases "
            f"(docs/optimizer.md OPZ-11): "
            f"**{lower} of {n_pairs}**; "
            f"with fewer transient runs on {fewer_t} of {n_pairs}, fewer frequency runs on {fewer_f} of "
            f"{n_pairs}; lower *and* fewer transient runs on {both} of {n_pairs}; below its final after "
            f"fewer transient runs than it spent on {passes} of {n_pairs}"
        )
    walls = [r["wall_s"] for n in sorted(cases) for r in cases[n].values()]
    if walls:
        L.append(f"- Wall time per case optimisation: {min(walls):.1f}–{max(walls):.1f} s on this machine")
    L.append("")
    L.append(f"Units: {', '.join(f'{m.upper()} {u}' for m, u in MARGIN_UNITS.items())}.")
    L.append("")
    return L


def study_target(run: Mapping[str, Any]) -> float:
    """The ACLDT issue's target improvement of a case: the study's improvement minus 5 points, 45 %
    where the study printed no final design (cases 5-6, "about 50 %")."""
    pub = run.get("published", {})
    z0 = pub.get("initial", {}).get("max_alpha_deg")
    z1 = pub.get("final", {}).get("max_alpha_deg")
    return 45.0 if not z0 or z1 is None else 100.0 * (z0 - z1) / z0 - 5.0


def _md_issue_targets(cases: dict[int, dict[str, dict]], key: str = "acldt") -> list[str]:
    """The ACLDT issue's two targets for the ACLDT run ``key``: per-case improvement and the pair ordering."""
    L = []
    name = method_name(key)
    rows = [(n, cases[n][key]) for n in sorted(cases) if key in cases[n]]
    misses = [n for n, r in rows if (_pct(r["initial"]["max_alpha_deg"], r["final"]["max_alpha_deg"]) or -1e9)
              < study_target(r) or not r["final"]["all_constraints_met"]]
    if rows:
        per = ", ".join(f"{n}: {_pct(r['initial']['max_alpha_deg'], r['final']['max_alpha_deg']) or 0:.1f} ≥ "
                        f"{study_target(r):.1f}" for n, r in rows)
        L.append(f"- {name} improves every case by at least the study's improvement minus 5 points (5–6: 45 %), "
                 f"every constraint met ({per}): " + ("**yes**" if not misses else
                                                     f"**no** on case(s) {', '.join(map(str, misses))}"))
    pairs = [(a, b) for a, b in ((1, 2), (3, 4), (5, 6)) if key in cases.get(a, {}) and key in cases.get(b, {})]
    if pairs:
        won = [(a, b) for a, b in pairs if (cases[b][key]["final"]["max_alpha_deg"] or math.inf)
               < (cases[a][key]["final"]["max_alpha_deg"] or math.inf)]
        L.append(f"- The alternative load relief beats the conventional under {name} on every pair: "
                 f"**{len(won)} of {len(pairs)}**"
                 + (f" ({', '.join(f'{a}/{b}' for a, b in won)})" if won else ""))
    return L


def _comparison(cases: dict[int, dict[str, dict]], modern: str,
                key: str = "acldt") -> tuple[int, int, int, int, int, int]:
    """(lower, fewer transient, fewer frequency, lower and fewer transient, passed earlier, pairs) of
    the modern method against the ACLDT run ``key``."""
    lower = fewer_t = fewer_f = both = passes = n_pairs = 0
    for n in sorted(cases):
        a, b = cases[n].get(key), cases[n].get(modern)
        if not (a and b):
            continue
        n_pairs += 1
        za, zb = a["final"]["max_alpha_deg"], b["final"]["max_alpha_deg"]
        ea, eb = a["evaluations"], b["evaluations"]
        is_lower = za is not None and zb is not None and zb < za
        lower += is_lower
        fewer_t += eb["transient"] < ea["transient"]
        fewer_f += eb["frequency"] < ea["frequency"]
        both += is_lower and eb["transient"] < ea["transient"]
        passed = _first_below(b, za)
        passes += passed is not None and passed < ea["transient"]
    return lower, fewer_t, fewer_f, both, passes, n_pairs


def _md_same_evaluator(cases: dict[int, dict[str, dict]], finals: Mapping[int, Mapping[str, Any]],
                       modern: str) -> list[str]:
    """Every run's final design re-run on one evaluator, beside the optimisers' own final values."""
    mod = method_name(modern)
    keys = _acldt_keys(cases)
    L = ["## Final designs on the same evaluator", ""]
    L.append(
        "Every run's final design re-run, when this report was built, on the in-process evaluator "
        f"(vehicle `{next(iter(finals.values()))['vehicle'] if finals else '–'}`, the run's IMU noise and "
        "seed), so their Max α compare like for like. ACLDT's iterates are judged on this evaluator "
        f"throughout; {mod}'s iterates carry its noise-free model's Max α, its final design the "
        "evaluator's. \"as run\": the optimiser's own final value."
    )
    L.append("")
    cols = [*keys, modern]
    L.append("| case | " + " | ".join(f"{method_name(k)} Max α" for k in cols) + " | "
             + " | ".join(f"{mod} lower than {method_name(k)} by %" for k in keys) + " | "
             + " | ".join(f"{method_name(k)} as run" for k in cols) + " |")
    L.append("|---" * (1 + 2 * len(cols) + len(keys)) + "|")
    for n in sorted(cases):
        if not all(k in finals[n] and k in cases[n] for k in cols):
            continue
        z = [finals[n][k]["max_alpha_deg"] for k in cols]
        ran = [cases[n][k]["final"]["max_alpha_deg"] for k in cols]
        L.append(f"| {n} | " + " | ".join(num(v) for v in z) + " | "
                 + " | ".join(num(_pct(za, z[-1]), "{:+.1f}") for za in z[:-1]) + " | "
                 + " | ".join(num(v) for v in ran) + " |")
    L.append("")
    return L


def _md_case_pictures(cases: dict[int, dict[str, dict]], modern: str) -> list[str]:
    """One picture per case: margin histories, the final designs' Bode plots and time histories."""
    L = ["## Case by case", ""]
    L.append(
        "For each case: top, every constrained margin over the iterations of both methods, against its "
        "constraint (solid) and the limit the error range allows (dashed; the shaded side fails); middle, "
        "the loop gain and phase of both final designs, the margins' search bands shaded; bottom, the "
        "angle of attack α and the nozzle deflection δ of both final designs in the design wind, with the "
        "actuator's deflection limits."
    )
    L.append("")
    for n in sorted(cases):
        r = next(iter(cases[n].values()))
        L.append(f"### Case {n}: {'first' if r['filter_order'] == 1 else 'fourth'}-order filter, "
                 f"{r['load_relief']} load relief, Q = {r['q_psf']:g} lb/ft²")
        L.append("")
        L.append(f"![Case {n}: margin histories, final Bode plots and time histories](case{n}.png)")
        L.append("")
    return L


def _md_acldt_starts(cases: dict[int, dict[str, dict]]) -> list[str]:
    """ACLDT's global step: per case, how the runs from every admissible initial basis ended."""
    L = ["## ACLDT from every initial basis (the project's extension)", "",
         "The project's extension of the study's tool: ACLDT runs once from every admissible initial basis (one "
         "design variable per constraint, the load-relief gains outside, A not singular; best-conditioned first, "
         "so start 1 is the study's basis rule) and keeps the best final: the runs end in different local minima "
         "(docs/optimizer.md, \"The global step\"). Finals of the runs that meet every constraint; `within 2 %`: "
         "runs ending within 2 % of the best.", "",
         "| case | starts | chosen: start, basis | best | median | worst | within 2 % | constraints not met |",
         "|---|---|---|---|---|---|---|---|"]
    any_rows = False
    for n, runs in sorted(cases.items()):
        a = runs.get(EVERY, {})
        starts, k = a.get("basis_starts"), a.get("chosen_basis_start")
        if not starts or not isinstance(k, int):
            continue
        any_rows = True
        met = met_finals(starts)
        best = met[0] if met else None
        near = sum(z <= 1.02 * best for z in met) if best else 0
        L.append(f"| {n} | {len(starts)} | {k}: {' '.join(starts[k - 1]['basis'])} | {num(best)} | "
                 f"{num(float(np.median(met)) if met else None)} | {num(met[-1] if met else None)} | {near} | "
                 f"{len(starts) - len(met)} |")
    L.append("")
    return L if any_rows else []


def _md_acldt_trace(cases: dict[int, dict[str, dict]]) -> list[str]:
    """The ACLDT trace: per case and ACLDT run, the loop counts (exchanges made and undone, minor loops
    rejected and why); then the full trace table of the last two major loops of ACLDT as the study ran
    it — where the run ended."""
    L = ["## ACLDT trace (where each run ends)", "",
         "Per case and run (the every-basis search: its winning run): major loops, minor loops accepted/rejected "
         "(and why), exchanges made/undone and the stop; then every minor loop of the last two major loops of "
         "ACLDT as the study ran it (`acldt optimize --case N --trace` prints the whole run). LP bounds: `+`/`-` "
         "the MLPL step limit up/down, `^`/`_` the absolute bound; exchanges `entering±>leaving`, `(flip)` a "
         "bound flip, `x` undone; Δ = predicted by the sensitivities → achieved by the full runs, over the "
         "minor loop's whole step.", "",
         "| case | run | major loops | minor accepted | rejected: fewer met / not lower | exchanges made | undone "
         "| stop |",
         "|---|---|---|---|---|---|---|---|"]
    tables: list[str] = []
    for n, runs in sorted(cases.items()):
        for key in ACLDT_KEYS:
            rows = runs.get(key, {}).get("trace")
            if not rows:
                continue
            row, table = _trace_summary(n, key, runs[key], rows)
            L.append(row)
            tables += table
    return L + tables + [""]


def _trace_summary(n: int, key: str, run: Mapping[str, Any], rows: list[dict]) -> tuple[str, list[str]]:
    """One ACLDT run's row of the trace summary and, for ACLDT as the study ran it, the trace table of
    its last two major loops (else no table)."""
    minors = [r for r in rows if r["minor"] is not None]
    ex = [e for r in minors for e in r["exchanges"]]
    undone = sum(e["undone"] for e in ex)
    fewer = sum(r["outcome"].startswith("rejected: fewer") for r in minors)
    lower = sum(r["outcome"].startswith("rejected: Max") for r in minors)
    majors = [r for r in rows if r["minor"] is None]
    row = (f"| {n} | {method_name(key)} | {len(majors)} | {len(minors) - fewer - lower} | {fewer} / {lower} "
           f"| {len(ex) - undone} | {undone} | {run['stop_reason']} |")
    if key != "acldt":
        return row, []
    last = {r["major"] for r in majors[-2:]}
    return row, (["", f"### Case {n}: the last two major loops", ""]
                 + trace_table([r for r in rows if r["major"] in last], list(run["constraints"])))


def markdown(results: Mapping[str, Any], cases: dict[int, dict[str, dict]],
              finals: Mapping[int, Mapping[str, Any]], modern: str, png_name: str) -> str:
    sections = (_md_header(results, modern, png_name), _md_six_cases(cases), _md_study_faithful_extension(cases),
                _md_modern_vs_acldt(cases, modern),
                _md_same_evaluator(cases, finals, modern), _md_alternative(cases), _md_weighting(cases),
                _md_targets(cases, modern), _md_acldt_starts(cases), _md_acldt_trace(cases),
                _md_case_pictures(cases, modern))
    return "\n".join(line for section in sections for line in section)
