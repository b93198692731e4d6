"""The six-case report: ACLDT and a modern method from the published starting points.

``run_cases`` runs both methods on the cases and returns a JSON-able results document (every number
the report prints comes from it); ``build_report`` writes ``report.md`` and ``report.png`` from such
a document, so a report can be rebuilt from a saved ``results.json`` without re-running anything.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from plant_sim.vehicle import PlantModel, Vehicle, default_vehicle

from ..analysis.cases import CASE_NUMBERS, MARGIN_UNITS, MARGINS, constraints_text, get_case, margin_symbol
from .acldt import met_finals
from .problem import Problem, evaluations_text
from .trace import trace_table

STUDY_IMPROVEMENT = (26.0, 52.0)  # published Max α improvements, % (spec §6)
STUDY_ALTERNATIVE = (6.0, 13.0)  # alternative vs conventional load relief, %
#: how the report runs the modern method (docs/optimizer.md "The global step"): the feasibility phase
#: first where the published start violates a constraint (cases 1, 2 and 4 violate PMR), then the
#: method iterated until it stalls (rtol 0) rather than stopped at its 1 % rule — the configuration
#: that reaches the far family of designs from the published starts
MODERN_OPTIONS = {"feasibility": "auto", "rtol": 0.0}


def weighting(pm: PlantModel, design: Mapping[str, float]) -> tuple[float | None, float]:
    """The study's weighting factor R and load-relief gain K_LR of a design (spec §2).

    θ_LR = K_LR·[R·α_ss(ΔV_N) + (1 − R)·α_ss(δ)] with α_ss(ΔV_N) = ΔV_N·M·l_cg/(N_α·(l_cp + l_cg)·T)
    and α_ss(δ) = −δ·F·l_cg/(N_α·l_cp), so K_LR = KV_LR/k_v + KD_LR/k_d and
    R = F(l_cp+l_cg)T·KV_LR / (F(l_cp+l_cg)T·KV_LR − M·l_cp·KD_LR) (``None`` when both gains are 0).
    """
    T = pm.vehicle.timing.sample_period_s
    kv, kd = float(design.get("kv_lr", 0.0)), float(design.get("kd_lr", 0.0))
    k_v = pm.m * pm.l_cg / (pm.n_alpha * (pm.l_cp + pm.l_cg) * T)
    k_d = -pm.f * pm.l_cg / (pm.n_alpha * pm.l_cp)
    a = pm.f * (pm.l_cp + pm.l_cg) * T * kv
    den = a - pm.m * pm.l_cp * kd
    r = None if den == 0.0 else a / den
    return r, kv / k_v + kd / k_d


def _point_extra(pm: PlantModel, params: Mapping[str, float]) -> dict[str, Any]:
    r, k = weighting(pm, params)
    return {"R": r, "K_LR": k}


def run_cases(
    cases: Sequence[int] = CASE_NUMBERS,
    modern: str = "sqp",
    vehicle: Vehicle | None = None,
    max_major: int | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run ACLDT and ``modern`` on every case from its published initial point (ACLDT from every
    admissible initial basis; ``modern`` with :data:`MODERN_OPTIONS`)."""
    from .methods import make_problem, run_method
    from .robust_design import run_design

    vehicle = vehicle or default_vehicle()
    progress = progress or (lambda s: None)
    runs = []
    cfg = None
    for n in cases:
        case = get_case(n)
        problem = Problem(case, vehicle)  # the published points' extras; each method runs on its own
        cfg = problem.cfg
        published = {}
        for pname, dp in case.points.items():
            published[pname] = {
                "max_alpha_deg": dp.published.get("max_alpha_deg"),
                "margins": {m: dp.published.get(m) for m in MARGINS},
                "params": dict(dp.params),
                "R_published": dp.weighting_r,
                **_point_extra(problem.pm, dp.params),
            }
        for method in ("acldt", modern):
            problem = make_problem(method, case, vehicle, cfg)
            say = (lambda s, n=n, m=method: progress(f"case {n} {m}: {s}"))
            if method == "acldt":  # its global step: every admissible initial basis (docs/optimizer.md)
                res = run_method(problem, method, max_major=max_major, progress=say)
            else:  # from where the published start violates a constraint, the phase first; to convergence
                res = run_design(problem, method, starts=("start",), max_major=max_major, progress=say,
                                 **MODERN_OPTIONS)
            j = res.to_json(problem)
            for key in ("initial", "final"):
                j[key].update(_point_extra(problem.pm, j[key]["params"]))
            j.update(
                filter_order=case.filter_order,
                load_relief=case.load_relief,
                q_psf=case.q_psf,
                constraints={
                    m: {"value": case.constraints.values[m], "range": case.constraints.ranges[m]}
                    for m in problem.margins
                },
                published=published,
            )
            runs.append(j)
            fz = j["final"]["max_alpha_deg"]
            progress(
                f"case {n} {method}: Max alpha {j['initial']['max_alpha_deg']:.4f} -> "
                f"{'diverged' if fz is None else f'{fz:.4f}'} deg, {constraints_text(j['final']['constraints_met'])}, "
                f"{evaluations_text(j['evaluations'])}, {j['wall_s']:.1f} s"
            )
    return {
        "vehicle": vehicle.name,
        "noise": cfg.noise if cfg else True,
        "seed": cfg.seed if cfg else 1,
        "modern": modern,
        "modern_options": dict(MODERN_OPTIONS),
        "runs": runs,
    }


# --- the report -----------------------------------------------------------------------------------


def _f(v: float | None, fmt: str = "{:.4f}") -> str:
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else fmt.format(v)


def _pct(a: float | None, b: float | None) -> float | None:
    """How much lower b is than a, in % of a."""
    if a is None or b is None or a == 0:
        return None
    return 100.0 * (a - b) / a


def _by_case(results: Mapping[str, Any]) -> dict[int, dict[str, dict]]:
    out: dict[int, dict[str, dict]] = {}
    for r in results["runs"]:
        out.setdefault(int(r["case"]), {})[r["method"]] = r
    return out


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
    """A method as the report names it: ``ACLDT``, ``SQP``, ``SLSQP``."""
    return method.upper()


def build_report(results: Mapping[str, Any], out_dir: str | Path,
                 vehicle: Vehicle | None = None) -> tuple[Path, Path]:
    """Write ``report.md``, ``report.png`` and one ``caseN.png`` per case into ``out_dir`` from a
    results document. The final designs are re-run on the in-process evaluator (``vehicle``, default
    the packaged one; the document's noise and seed) for their Bode plots, time histories and Max α."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    modern = results.get("modern", "sqp")
    cases = _by_case(results)
    finals = final_designs(results, vehicle)
    md = out / "report.md"
    png = out / "report.png"
    md.write_text(_markdown(results, cases, finals, modern, png.name))
    _plot(cases, finals, modern, png)
    for n in sorted(cases):
        _plot_case(n, cases[n], finals[n], modern, out / f"case{n}.png")
    return md, png


def final_designs(results: Mapping[str, Any], vehicle: Vehicle | None = None) -> dict[int, dict[str, Any]]:
    """Every case's final designs re-run on one in-process evaluator: per case ``vehicle``,
    ``bands``, ``delta_limit_deg`` and per method ``max_alpha_deg`` (None: diverged), ``t``,
    ``alpha_deg``, ``delta_deg`` and the loop ``curves`` (:func:`~acldt_opt.analysis.plots.loop_curves`)."""
    import numpy as np

    from ..analysis.evaluator import InProcessEvaluator
    from ..analysis.plots import loop_curves
    from ..analysis.transient import TransientConfig

    vehicle = vehicle or default_vehicle()
    out: dict[int, dict[str, Any]] = {}
    for n, runs in sorted(_by_case(results).items()):
        first = next(iter(runs.values()))
        cfg = TransientConfig(noise=bool(results.get("noise", True)), seed=int(results.get("seed", 1)),
                              backend=first.get("backend", "float64"))
        ev = InProcessEvaluator(get_case(n), vehicle, cfg)
        tables = [ev.table(r["final"]["params"]) for r in runs.values()]
        res = ev.transients(tables, record=True)
        entry: dict[str, Any] = {"vehicle": vehicle.name, "bands": ev.engine.bands,
                                 "delta_limit_deg": vehicle.actuator.limit_deg}
        for k, (method, table) in enumerate(zip(runs, tables)):
            entry[method] = {
                "max_alpha_deg": None if res.diverged[k] else float(res.max_alpha_deg[k]),
                "t": res.t,
                "alpha_deg": np.degrees(res.history["alpha"][:, k]),
                "delta_deg": np.degrees(res.history["delta"][:, k]),
                "curves": loop_curves(ev.engine, table),
            }
        out[n] = entry
    return out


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
        f"Methods: ACLDT (the study's tool, spec §5), one run from every admissible initial basis, the best "
        f"final kept, and {method_name(modern)}{_modern_settings(results)} (docs/optimizer.md, \"The global step\"). "
        "Max α in degrees; margins in dB and degrees; published values in parentheses."
    )
    L.append("")
    L.append(f"![Max alpha per case and convergence]({png_name})")
    L.append("")
    L.append(
        "Top: Max α of the published designs and of both methods' final designs, the finals re-run on the "
        "same evaluator. Below: Max α over the transient runs spent, one point per iterate; "
        f"{method_name(modern)}'s iterates show its noise-free model's Max α, the stars its final design "
        "on the evaluator; ACLDT's iterates are its chosen start's (counted from that run's own start), its "
        "star at the transient runs of the whole search over every initial basis. Each case's margin histories, final Bode plots and time histories follow at the end."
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
                txt = _f(v, "{:.2f}")
                if m in met and not met[m]:
                    txt += " ✗"
                cells.append(txt)
            L.append(
                f"| {n} | {'1st' if r['filter_order'] == 1 else '4th'}, {r['load_relief']}, {r['q_psf']:g} "
                f"| {method_name(method)} | {_f(zi)} ({_f(pi)}) | {_f(zf)} ({_f(pf)}) "
                f"| {_f(_pct(zi, zf), '{:.1f}')} ({_f(_pct(pi, pf), '{:.1f}')}) "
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


def _md_modern_vs_acldt(cases: dict[int, dict[str, dict]], modern: str) -> list[str]:
    """The modern method against ACLDT, case by case."""
    L: list[str] = []
    mod = method_name(modern)
    L.append(f"## {mod} against ACLDT")
    L.append("")
    L.append(
        f"| case | ACLDT final | {mod} final | {mod} lower by % | ACLDT transient / frequency runs "
        f"| {mod} transient / frequency runs | {mod} transient runs to pass ACLDT's final "
        f"| ACLDT wall s | {mod} wall s |"
    )
    L.append("|---|---|---|---|---|---|---|---|---|")
    for n in sorted(cases):
        a, b = cases[n].get("acldt"), cases[n].get(modern)
        if not (a and b):
            continue
        za, zb = a["final"]["max_alpha_deg"], b["final"]["max_alpha_deg"]
        ea, eb = a["evaluations"], b["evaluations"]
        passed = _first_below(b, za)
        L.append(
            f"| {n} | {_f(za)} | {_f(zb)} | {_f(_pct(za, zb), '{:+.1f}')} | {ea['transient']} / "
            f"{ea['frequency']} | {eb['transient']} / {eb['frequency']} "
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
                f"{_f(pc)} → {_f(pa)} ({_f(_pct(pc, pa), '{:+.1f}')} %)"
                if pc and pa
                else "no published finals"
            )
            L.append(
                f"| {c}, {alt} | {method_name(method)} | {_f(zc)} | {_f(za)} | {_f(_pct(zc, za), '{:+.1f}')} | {pub} |"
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
                f"| {_f(pubf['R'], '{:.3f}')} | {_f(pubf['K_LR'], '{:.3f}')} "
                f"| {_f(pubf['R_published'], '{:.3f}')} |"
            )
        for method, r in cases[n].items():
            p = r["final"]["params"]
            L.append(
                f"| {n} | {method_name(method)} final | {p['kv_lr']:.4g} | {p.get('kd_lr', 0.0):.4g} "
                f"| {_f(r['final']['R'], '{:.3f}')} | {_f(r['final']['K_LR'], '{:.3f}')} | |"
            )
    L.append("")

    return L


def _md_targets(cases: dict[int, dict[str, dict]], modern: str) -> list[str]:
    """The issue's targets, each with its verdict."""
    L: list[str] = []
    lower, fewer_t, fewer_f, both, passes, n_pairs = _comparison(cases, modern)
    acl = [cases[n]["acldt"] for n in sorted(cases) if "acldt" in cases[n]]
    imps = [_pct(r["initial"]["max_alpha_deg"], r["final"]["max_alpha_deg"]) for r in acl]
    imps_ok = [i for i in imps if i is not None]
    all_met = [r for n in sorted(cases) for r in cases[n].values() if not r["final"]["all_constraints_met"]]
    L.append("## Targets")
    L.append("")
    L.append(
        "- Every final design meets all its constraints (spec rule): "
        + (
            "**yes**"
            if not all_met
            else "**no** — " + ", ".join(f"case {r['case']} {r['method']}" for r in all_met)
        )
    )
    if imps_ok:
        below = [r["case"] for r, i in zip(acl, imps) if i is None or i < STUDY_IMPROVEMENT[0]]
        L.append(
            f"- ACLDT improves Max α by at least the study's "
            f"{STUDY_IMPROVEMENT[0]:g}–{STUDY_IMPROVEMENT[1]:g} %: "
            f"improvements {min(imps_ok):.1f}–{max(imps_ok):.1f} % — "
            + ("**yes**" if not below else f"**no** on case(s) {', '.join(map(str, below))}")
        )
    L += _md_issue_targets(cases)
    L.append(
        f"- {method_name(modern)} lower Max α than ACLDT on at least five of six cases: "
        f"**{lower} of {n_pairs}**; "
        f"with fewer transient runs on {fewer_t} of {n_pairs}, fewer frequency runs on {fewer_f} of "
        f"{n_pairs}; lower *and* fewer transient runs on {both} of {n_pairs}; below ACLDT's final after "
        f"fewer transient runs than ACLDT spent on {passes} of {n_pairs}"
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


def _md_issue_targets(cases: dict[int, dict[str, dict]]) -> list[str]:
    """The ACLDT issue's two targets: per-case improvement and the pair ordering under ACLDT."""
    L = []
    rows = [(n, cases[n]["acldt"]) for n in sorted(cases) if "acldt" in cases[n]]
    misses = [n for n, r in rows if (_pct(r["initial"]["max_alpha_deg"], r["final"]["max_alpha_deg"]) or -1e9)
              < study_target(r) or not r["final"]["all_constraints_met"]]
    if rows:
        per = ", ".join(f"{n}: {_pct(r['initial']['max_alpha_deg'], r['final']['max_alpha_deg']) or 0:.1f} ≥ "
                        f"{study_target(r):.1f}" for n, r in rows)
        L.append("- ACLDT improves every case by at least the study's improvement minus 5 points (5–6: 45 %), "
                 f"every constraint met ({per}): " + ("**yes**" if not misses else
                                                     f"**no** on case(s) {', '.join(map(str, misses))}"))
    pairs = [(a, b) for a, b in ((1, 2), (3, 4), (5, 6)) if "acldt" in cases.get(a, {}) and "acldt" in cases.get(b, {})]
    if pairs:
        won = [(a, b) for a, b in pairs if (cases[b]["acldt"]["final"]["max_alpha_deg"] or math.inf)
               < (cases[a]["acldt"]["final"]["max_alpha_deg"] or math.inf)]
        L.append(f"- The alternative load relief beats the conventional under ACLDT on every pair: "
                 f"**{len(won)} of {len(pairs)}**"
                 + (f" ({', '.join(f'{a}/{b}' for a, b in won)})" if won else ""))
    return L


def _comparison(cases: dict[int, dict[str, dict]], modern: str) -> tuple[int, int, int, int, int, int]:
    """(lower, fewer transient, fewer frequency, lower and fewer transient, passed earlier, pairs) of
    the modern method against ACLDT."""
    lower = fewer_t = fewer_f = both = passes = n_pairs = 0
    for n in sorted(cases):
        a, b = cases[n].get("acldt"), cases[n].get(modern)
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
    """Both methods' final designs re-run on one evaluator, beside the optimisers' own final values."""
    mod = method_name(modern)
    L = ["## Final designs on the same evaluator", ""]
    L.append(
        "Both methods' final designs re-run, when this report was built, on the in-process evaluator "
        f"(vehicle `{next(iter(finals.values()))['vehicle'] if finals else '–'}`, the run's IMU noise and "
        "seed), so their Max α compare like for like. ACLDT's iterates are judged on this evaluator "
        f"throughout; {mod}'s iterates carry its noise-free model's Max α, its final design the "
        "evaluator's. \"as run\": the optimiser's own final value."
    )
    L.append("")
    L.append(f"| case | ACLDT Max α | {mod} Max α | {mod} lower by % | ACLDT as run | {mod} as run |")
    L.append("|---|---|---|---|---|---|")
    for n in sorted(cases):
        a, b = finals[n].get("acldt"), finals[n].get(modern)
        if not (a and b):
            continue
        za, zb = a["max_alpha_deg"], b["max_alpha_deg"]
        ra, rb = (cases[n][m]["final"]["max_alpha_deg"] for m in ("acldt", modern))
        L.append(f"| {n} | {_f(za)} | {_f(zb)} | {_f(_pct(za, zb), '{:+.1f}')} | {_f(ra)} | {_f(rb)} |")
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
    L = ["## ACLDT from every initial basis", "",
         "ACLDT runs once from every admissible initial basis (one design variable per constraint, the "
         "load-relief gains outside, A not singular; best-conditioned first) and keeps the best final: the "
         "runs end in different local minima (docs/optimizer.md, \"The global step\"). Finals of the runs "
         "that meet every constraint; `within 2 %`: runs ending within 2 % of the best.", "",
         "| case | starts | chosen: start, basis | best | median | worst | within 2 % | constraints not met |",
         "|---|---|---|---|---|---|---|---|"]
    any_rows = False
    for n, runs in sorted(cases.items()):
        a = runs.get("acldt", {})
        starts, k = a.get("basis_starts"), a.get("chosen_basis_start")
        if not starts or not isinstance(k, int):
            continue
        any_rows = True
        met = met_finals(starts)
        best = met[0] if met else None
        near = sum(z <= 1.02 * best for z in met) if best else 0
        L.append(f"| {n} | {len(starts)} | {k}: {' '.join(starts[k - 1]['basis'])} | {_f(best)} | "
                 f"{_f(float(np.median(met)) if met else None)} | {_f(met[-1] if met else None)} | {near} | "
                 f"{len(starts) - len(met)} |")
    L.append("")
    return L if any_rows else []


def _md_acldt_trace(cases: dict[int, dict[str, dict]]) -> list[str]:
    """The ACLDT trace: per case, the loop counts (exchanges made and undone, minor loops rejected and
    why) and the full trace table of the last two major loops — where the run ended."""
    L = ["## ACLDT trace (where each run ends)", "",
         "Per case: major loops, minor loops accepted/rejected (and why), exchanges made/undone and the "
         "stop; then every minor loop of the last two major loops (`acldt optimize --case N --trace` prints "
         "the whole run). LP bounds: `+`/`-` the MLPL step limit up/down, `^`/`_` the absolute bound; "
         "exchanges `entering±>leaving`, `(flip)` a bound flip, `x` undone; Δ = predicted by the "
         "sensitivities → achieved by the full runs, over the minor loop's whole step.", "",
         "| case | major loops | minor accepted | rejected: fewer met / not lower | exchanges made | undone | stop |",
         "|---|---|---|---|---|---|---|"]
    tables: list[str] = []
    for n, runs in cases.items():
        rows = runs.get("acldt", {}).get("trace")
        if not rows:
            continue
        minors = [r for r in rows if r["minor"] is not None]
        ex = [e for r in minors for e in r["exchanges"]]
        undone = sum(e["undone"] for e in ex)
        fewer = sum(r["outcome"].startswith("rejected: fewer") for r in minors)
        lower = sum(r["outcome"].startswith("rejected: Max") for r in minors)
        majors = [r for r in rows if r["minor"] is None]
        L.append(f"| {n} | {len(majors)} | {len(minors) - fewer - lower} | {fewer} / {lower} | {len(ex) - undone} | "
                 f"{undone} | {runs['acldt']['stop_reason']} |")
        last = {r["major"] for r in majors[-2:]}
        tables += ["", f"### Case {n}: the last two major loops", ""]
        tables += trace_table([r for r in rows if r["major"] in last], list(runs["acldt"]["constraints"]))
    return L + tables + [""]


def _markdown(results: Mapping[str, Any], cases: dict[int, dict[str, dict]],
              finals: Mapping[int, Mapping[str, Any]], modern: str, png_name: str) -> str:
    sections = (_md_header(results, modern, png_name), _md_six_cases(cases), _md_modern_vs_acldt(cases, modern),
                _md_same_evaluator(cases, finals, modern), _md_alternative(cases), _md_weighting(cases),
                _md_targets(cases, modern), _md_acldt_starts(cases), _md_acldt_trace(cases),
                _md_case_pictures(cases, modern))
    return "\n".join(line for section in sections for line in section)


_METHOD_COLOURS = ("tab:blue", "tab:red")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _plot(cases: dict[int, dict[str, dict]], finals: Mapping[int, Mapping[str, Any]], modern: str,
          path: Path) -> None:
    """The summary: Max α per case (published, and both finals on the same evaluator) and every
    case's convergence."""
    import numpy as np

    plt = _pyplot()
    fig = plt.figure(figsize=(13, 9))
    gs = fig.add_gridspec(3, 3, height_ratios=(1.2, 1, 1))
    ax = fig.add_subplot(gs[0, :])
    ns = sorted(cases)
    mod = method_name(modern)

    def evaluated(method: str):
        return lambda n: finals[n].get(method, {}).get("max_alpha_deg")

    series = [
        ("published initial", lambda n: next(iter(cases[n].values()))["published"]["initial"]["max_alpha_deg"],
         "0.75"),
        ("initial (this vehicle)", lambda n: next(iter(cases[n].values()))["initial"]["max_alpha_deg"], "0.55"),
        ("published final",
         lambda n: next(iter(cases[n].values()))["published"].get("final", {}).get("max_alpha_deg"), "tab:olive"),
        ("ACLDT final", evaluated("acldt"), _METHOD_COLOURS[0]),
        (f"{mod} final", evaluated(modern), _METHOD_COLOURS[1]),
    ]
    w = 0.16
    for k, (label, get, colour) in enumerate(series):
        vals = [get(n) for n in ns]
        xs = np.arange(len(ns)) + (k - 2) * w
        ax.bar(xs, [np.nan if v is None else v for v in vals], w, label=label, color=colour)
    ax.set_xticks(np.arange(len(ns)), [f"case {n}" for n in ns])
    ax.set_ylabel("Max α (deg)")
    top = max((v for _, get, _ in series for v in (get(n) for n in ns) if v is not None), default=1.0)
    ax.set_ylim(0, 1.3 * top)
    ax.legend(ncol=5, fontsize=8, loc="upper right")
    ax.set_title("Max α: published, and both methods' final designs re-run on the same evaluator")
    for i, n in enumerate(ns[:6]):
        _plot_convergence(fig.add_subplot(gs[1 + i // 3, i % 3]), n, cases[n], finals[n], modern, legend=i == 0)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_convergence(a, n: int, runs: Mapping[str, dict], final: Mapping[str, Any], modern: str,
                      legend: bool) -> None:
    """Max α over the transient runs of both methods; a star: the final design on the evaluator."""
    for method, colour in zip(("acldt", modern), _METHOD_COLOURS):
        r = runs.get(method)
        if not r:
            continue
        h = [row for row in r["history"] if row["max_alpha_deg"] is not None]
        model = any("model_max_alpha_deg" in row for row in h)
        a.plot([row["evaluations"]["transient"] for row in h], [row["max_alpha_deg"] for row in h], "o-", ms=3,
               color=colour, label=method_name(method) + (" iterates (its model)" if model else " iterates"))
        z = final.get(method, {}).get("max_alpha_deg")
        if z is not None:
            a.axhline(z, color=colour, lw=0.7, ls="--")
            a.plot(r["evaluations"]["transient"], z, "*", ms=11, color=colour, mec="k", mew=0.5,
                   label=f"{method_name(method)} final (evaluator)")
    a.set_title(f"case {n}", fontsize=9)
    a.set_xlabel("transient runs", fontsize=8)
    a.set_ylabel("Max α (deg)", fontsize=8)
    a.tick_params(labelsize=7)
    if legend:
        a.legend(fontsize=6.5)


def _plot_case(n: int, runs: Mapping[str, dict], final: Mapping[str, Any], modern: str, path: Path) -> None:
    """One case: margin histories (top), the final designs' Bode plots (middle) and time histories
    (bottom), both methods on the same axes."""
    plt = _pyplot()
    names = [m for m in MARGINS if m in next(iter(runs.values()))["constraints"]]
    fig = plt.figure(figsize=(15, 11))
    gs = fig.add_gridspec(3, 2 * len(names), height_ratios=(1, 1.2, 1))
    for k, m in enumerate(names):
        _plot_margin_history(fig.add_subplot(gs[0, 2 * k:2 * k + 2]), m, runs, modern, legend=k == 0)
    half = len(names)
    ax_g = fig.add_subplot(gs[1, :half])
    ax_p = fig.add_subplot(gs[1, half:], sharex=ax_g)
    _plot_final_bode(ax_g, ax_p, final, modern)
    ax_a = fig.add_subplot(gs[2, :half])
    ax_d = fig.add_subplot(gs[2, half:], sharex=ax_a)
    _plot_final_transients(ax_a, ax_d, final, modern)
    r = next(iter(runs.values()))
    fig.suptitle(f"Case {n} ({'first' if r['filter_order'] == 1 else 'fourth'}-order filter, "
                 f"{r['load_relief']} load relief, Q = {r['q_psf']:g} lb/ft²): ACLDT and {method_name(modern)}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _plot_margin_history(a, name: str, runs: Mapping[str, dict], modern: str, legend: bool) -> None:
    """Margin ``name`` over the iterations of both methods, against its constraint and error range."""
    cons = next(iter(runs.values()))["constraints"][name]
    c, rng = cons["value"], cons["range"]
    limit = c + rng if name in ("gmh", "gmb") else c - rng  # the spec's rule: value ± range against c
    for method, colour in zip(("acldt", modern), _METHOD_COLOURS):
        r = runs.get(method)
        if not r:
            continue
        rows = [row for row in r["history"] if row["margins"].get(name) is not None]
        a.plot([row["iteration"] for row in rows], [row["margins"][name] for row in rows], "o-", ms=3,
               color=colour, label=method_name(method))
    a.axhline(c, color="k", lw=1, label="constraint")
    a.axhline(limit, color="k", lw=0.8, ls="--", label="limit (error range)")
    lo, hi = a.get_ylim()
    span = max(hi - lo, 4 * rng)
    a.axhspan(limit, limit + span if name in ("gmh", "gmb") else limit - span, color="crimson", alpha=0.08)
    a.set_ylim(min(lo, limit - rng), max(hi, limit + rng))
    a.set_title(f"{name.upper()} ({margin_symbol(name)}): constraint {c:g} ± {rng:g}", fontsize=9)
    a.set_xlabel("iteration", fontsize=8)
    a.tick_params(labelsize=7)
    if legend:
        a.legend(fontsize=6.5)


def _plot_final_bode(ax_g, ax_p, final: Mapping[str, Any], modern: str) -> None:
    """Gain and phase of both final designs, the bands shaded and named."""
    from ..analysis.plots import shade_bands

    for method, colour in zip(("acldt", modern), _METHOD_COLOURS):
        f = final.get(method)
        if not f:
            continue
        cv = f["curves"]
        ax_g.semilogx(cv["omega"], cv["gain_db"], color=colour, lw=1, label=f"{method_name(method)} final")
        ax_p.semilogx(cv["omega"], cv["phase_deg"], color=colour, lw=1)
    ax_g.axhline(0, color="grey", lw=0.8)
    lo_p, hi_p = ax_p.get_ylim()
    for k in range(-4, 2):
        ax_p.axhline(-180 + 360 * k, color="grey", lw=0.8, ls="--")
    ax_p.set_ylim(max(lo_p, -900), hi_p)
    shade_bands((ax_g, ax_p), final["bands"], label_ax=ax_g)
    shade_bands((), final["bands"], label_ax=ax_p)
    lo_g, hi_g = ax_g.get_ylim()
    ax_g.set_ylim(max(lo_g, -60), min(hi_g, 60))
    ax_g.set_ylabel("|L| (dB)")
    ax_p.set_ylabel("∠L (deg)")
    for ax in (ax_g, ax_p):
        ax.set_xlabel("ω (rad/s)")
        ax.grid(True, which="both", alpha=0.3)
    ax_g.legend(fontsize=7, loc="lower left")


def _plot_final_transients(ax_a, ax_d, final: Mapping[str, Any], modern: str) -> None:
    """α and δ of both final designs in the design wind, δ against the actuator's limits."""
    import numpy as np

    for method, colour in zip(("acldt", modern), _METHOD_COLOURS):
        f = final.get(method)
        if not f:
            continue
        z = f["max_alpha_deg"]
        ax_a.plot(f["t"], f["alpha_deg"], color=colour, lw=1,
                  label=f"{method_name(method)}: Max α {_f(z)}°")
        peak = float(np.max(np.abs(f["delta_deg"]))) if len(f["delta_deg"]) else float("nan")
        ax_d.plot(f["t"], f["delta_deg"], color=colour, lw=1, label=f"{method_name(method)}: peak |δ| {peak:.2f}°")
    lim = final["delta_limit_deg"]
    for y in (-lim, lim):
        ax_d.axhline(y, color="k", lw=0.8, ls="--")
    ax_d.text(0.0, lim, f" ±{lim:g}° deflection limit", va="bottom", fontsize=7)
    ax_d.set_ylim(-1.15 * lim, 1.15 * lim)
    ax_a.set_ylabel("α (deg)")
    ax_d.set_ylabel("δ (deg)")
    for ax in (ax_a, ax_d):
        ax.set_xlabel("t (s)")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
