"""Plain-language readings of the bench tables, computed from the aggregates (no canned
claims): safety first, then who tracks best, the comparison with pi*, the paper's method,
the Pareto fronts and the components' effects. An ordering or an improvement on pi* is
claimed only where the 95 % intervals over seeds support it (mjadapt.bench.stats)."""

from __future__ import annotations

import numpy as np

from mjadapt.bench import stats
from mjadapt.bench.tables import (RATIO_FIELD, _factorial_cells, fmt, interval_of, is_oracle, online_pairs,
                                  pareto_front, ratio_text, unsafe)


def safety_reading(agg: list[dict]) -> list[str]:
    """Safety first: who left its hard constraints, how close the closest came, what +safe did."""
    out = []
    checked = [a for a in agg if a.get("hard_violation_s") is not None]
    if not checked:
        return out
    bad = [a for a in checked if unsafe(a)]
    if bad:
        out.append("**Safety first.** Left a hard constraint (collided or left the road) in some seed: "
                   + ", ".join(f"`{a['method']}` ({fmt(a['hard_violation_s'])} s"
                               + (f", min gap {fmt(a['min_gap_m'])} m" if a.get("min_gap_m") is not None else "")
                               + ")" for a in bad) + ".")
    else:
        out.append("**Safety first.** No method left a hard constraint"
                   + (f"; smallest gap {fmt(min(a['min_gap_m'] for a in checked if a.get('min_gap_m') is not None))} m"
                      if any(a.get("min_gap_m") is not None for a in checked) else "") + ".")
    safe = [a for a in checked if a.get("safety_interventions") is not None]
    if safe:
        out.append("`+safe` intervened in " + ", ".join(
            f"`{a['method']}` {fmt(a['safety_interventions'])}" for a in safe) + " steps (mean over seeds); "
            + ("every `+safe` method kept its hard constraints." if not any(unsafe(a) for a in safe)
               else "**a `+safe` method left its hard constraints**: " + ", ".join(
                   f"`{a['method']}`" for a in safe if unsafe(a)) + "."))
    return out


def front_reading(agg: list[dict]) -> list[str]:
    """Sentences naming the methods on the tracking-vs-smoothness fronts (the Pareto plot)."""
    out = []
    by = {a["method"]: a for a in agg}
    none = by.get("none")
    for key, what in (("tracking_error_mean", "tracking error"), ("path_error_mean", "path error")):
        front = pareto_front(agg, key)
        if not front:
            continue

        def cell(m):
            a = by[m]
            rel = "" if not none or not none.get(key) or not none.get("action_total_variation") else \
                f" ({a[key] / none[key]:.2f}× π*'s error at {a['action_total_variation'] / none['action_total_variation']:.2f}× its TV)"
            return f"`{m}`{rel}"
        out.append(f"Front of {what} against action total variation (methods on the learned surrogates "
                   f"and π*; no other such method has a lower mean on both): " + ", ".join(cell(m) for m in front) + ".")
        wide = [m for m in pareto_front(agg, key, intervals=True) if m not in front]
        if any(interval_of(a, key) is not None and interval_of(a, key).low is None for a in agg):
            out.append("(One seed: no intervals, so the front is of single runs.)")
        elif wide:
            out.append("Within the 95 % intervals no method beats these on both either (dominated only by "
                       "means whose intervals overlap): " + ", ".join(f"`{m}`" for m in wide) + ".")
    return out


def ratio_to_none(a: dict, none: dict) -> stats.Interval:
    """A method's tracking-error ratio to ``none`` with its paired interval (from the
    aggregate; the plain ratio of the means, without bounds, where it has none)."""
    if a.get(RATIO_FIELD) is not None:
        return interval_of(a, RATIO_FIELD)
    return stats.Interval(a["tracking_error_mean"] / none["tracking_error_mean"], None, None, a.get("seeds") or 0)


def leading_group(cands: list[dict], key: str = "tracking_error_mean") -> tuple[list[dict], bool]:
    """The methods tied with the lowest mean of ``key`` within the 95 % intervals (lowest
    first) and whether intervals exist (False with one seed: then only the lowest)."""
    ivs = {a["method"]: interval_of(a, key) for a in cands if a.get(key) is not None}
    if not ivs:
        return [], False
    by = {a["method"]: a for a in cands}
    if any(iv.low is None for iv in ivs.values()):
        return [by[min(ivs, key=lambda m: ivs[m].point)]], False
    return [by[m] for m in stats.tie_groups(ivs)[0]], True


def leader_sentence(cands: list[dict], verb: str, key: str = "tracking_error_mean") -> str:
    """Who is best on ``key``, claimed only as far as the intervals separate it."""
    lead, has_iv = leading_group(cands, key)
    first = lead[0]
    value = stats.cell(interval_of(first, key))
    if not has_iv:
        return (f"`{first['method']}` {verb} on one seed (mean {value}; no interval, so the ordering "
                "is not established).")
    if len(lead) == 1:
        return f"`{first['method']}` {verb}: mean {value}, its interval clear of every other method's."
    return (f"lowest mean `{first['method']}` ({value}), tied within the 95 % intervals with "
            + ", ".join(f"`{a['method']}`" for a in lead[1:]) + ": no ordering among them is claimed.")


def versus_none_sentence(cands: list[dict], none: dict) -> str:
    """Which (safe) methods the paired intervals put below / above pi*, and how many are tied."""
    rs = {a["method"]: ratio_to_none(a, none) for a in cands}
    if not rs or any(r.low is None for r in rs.values()):
        return "With one seed there are no intervals: no improvement on π* is claimed."
    better = [m for m, r in rs.items() if r.high < 1]
    worse = [m for m, r in rs.items() if r.low > 1]
    tied = len(rs) - len(better) - len(worse)

    def p(m):
        v = next(a for a in cands if a["method"] == m).get("p_improve_vs_none")
        return "" if v is None else f" (P(beats π*) {v:.2g})"
    return ("Improves on π* within the 95 % interval (ratio below 1): "
            + (", ".join(f"`{m}`{p(m)}" for m in better) if better else "no method") + "; worse: "
            + (", ".join(f"`{m}`" for m in worse) if worse else "no method")
            + f"; tied with π* within the interval: {tied} method{'s' if tied != 1 else ''}.")


def reading(agg: list[dict], task, steps: int, collisions_at: dict[str, float] | None = None) -> list[str]:
    """Plain-language facts computed from the aggregated table (no canned claims)."""
    by = {a["method"]: a for a in agg}
    scored = [a for a in agg if a["tracking_error_mean"] is not None]
    if not scored:
        return ["No finished runs."]
    out = safety_reading(agg)
    bad = {a["method"] for a in scored if unsafe(a)}
    overall = min(scored, key=lambda a: a["tracking_error_mean"])
    scored = [a for a in scored if a["method"] not in bad] or scored   # safety first: unsafe never "best"
    best = min(scored, key=lambda a: a["tracking_error_mean"])
    if overall["method"] in bad:
        out.append(f"`{overall['method']}` has the lowest tracking error ({fmt(overall['tracking_error_mean'])}) "
                   "but left its hard constraints, so it is not counted as tracking best.")
    kept = " of the methods that kept their hard constraints" if bad and best["method"] not in bad else ""
    out.append(leader_sentence(scored, "tracks τ_opt best" + kept))
    if is_oracle(best["method"]):
        adapters = [a for a in scored if not is_oracle(a["method"])]
        if adapters:
            out.append(f"`{best['method']}` reads the real MuJoCo model (an oracle); on the learned surrogates: "
                       + leader_sentence(adapters, "tracks best"))
    none = by.get("none")
    if none and none["tracking_error_mean"]:
        ratios = sorted(((ratio_to_none(a, none), a["method"]) for a in agg
                         if a["method"] != "none" and a["tracking_error_mean"] is not None),
                        key=lambda t: (t[0].point, t[1]))
        if ratios:
            out.append("Mean tracking error relative to `none` (π* unchanged, "
                       f"{fmt(none['tracking_error_mean'])}"
                       + (", itself unsafe here" if "none" in bad else "")
                       + "; paired by seed, 95 % interval): "
                       + ", ".join(f"`{m}` {ratio_text(r)}" + (" (unsafe: not better)" if m in bad else "")
                                   for r, m in ratios) + ".")
            out.append(versus_none_sentence([by[m] for _, m in ratios if m not in bad], none))
        paper = by.get("paper-sdp+cmp") or by.get("paper-sdp")
        if paper and paper["tracking_error_mean"] is not None:
            r = ratio_to_none(paper, none)
            d = r.point - 1
            if paper["method"] in bad:
                verdict = "left its hard constraints (collided or left the road), so it is not better than `none`"
            elif abs(d) < 0.01:
                verdict = "does not change the tracking error of `none` (difference below 1 %)"
            elif r.low is None:
                verdict = (f"has {100 * abs(d):.3g} % {'lower' if d < 0 else 'higher'} tracking error than "
                           "`none` in one seed (no interval: no ordering claimed)")
            elif r.high < 1:
                verdict = f"improves on `none` by {-100 * d:.3g} % (ratio {ratio_text(r)}: below 1 in the interval)"
            elif r.low > 1:
                verdict = f"is worse than `none` by {100 * d:.3g} % (ratio {ratio_text(r)}: above 1 in the interval)"
            else:
                verdict = f"is tied with `none` within the 95 % interval (ratio {ratio_text(r)})"
            kept_steps, fb = paper.get("compare_kept_policy_steps"), paper["fallback_steps"]
            tail = "" if kept_steps is None else (f"; its comparison step kept π* in {fmt(kept_steps)} of {steps} "
                                                  "steps on average")
            tail += "" if not fb else f", its solver failed in {fmt(fb)}"
            out.append(f"The paper's method `{paper['method']}` {verdict}{tail}.")
    if any(a["collisions"] is not None for a in agg):
        n = agg[0]["seeds"]
        hit = [a["method"] for a in agg if a["collisions"]]
        safe = [a["method"] for a in agg if a["collisions"] == 0]
        when = collisions_at or {}
        if none and none["collisions"]:
            out.append(f"`none` collided with the lead car in {none['collisions']} of {n} seeds"
                       + (f" (first at t = {when['none']:g} s)" if "none" in when else "")
                       + "; collision-free in every seed: "
                       + (", ".join(f"`{m}`" for m in safe) or "no method") + ".")
            others = [m for m in hit if m != "none"]
            if others:
                out.append("Also collided: " + ", ".join(
                    f"`{m}`" + (f" (t = {when[m]:g} s)" if m in when else "") for m in others) + ".")
        elif hit:
            out.append("Collisions in some seed: " + ", ".join(
                f"`{m}`" + (f" (t = {when[m]:g} s)" if m in when else "") for m in hit) + ".")
        else:
            gaps = [a["min_gap_m"] for a in agg if a["min_gap_m"] is not None]
            out.append(f"No method collided in this horizon ({steps} steps = {steps * task.episode.dt:g} s); "
                       f"smallest gap {fmt(min(gaps) if gaps else None)} m.")
        paper_t = task.bench.paper_collision_s
        if paper_t is not None and steps * task.episode.dt < paper_t:
            out.append(f"The horizon ({steps * task.episode.dt:g} s) ends before the paper's collision "
                       f"without adaptation (t = {paper_t:g} s), so collisions cannot be compared with it here.")
        elif paper_t is not None:
            out.append(f"(The paper reports a collision without adaptation at t = {paper_t:g} s.)")
    outside = sum(a.get("certificate_soundness_outside") or 0 for a in agg)
    fails = sum(a.get("certificate_failures") or 0 for a in agg)
    checked = [a for a in agg if a.get("certificate_soundness_outside") is not None]
    if checked:
        out.append(("No sample of the true state set left the certified reach set in any run"
                    if outside == 0 else f"**{fmt(outside)} samples of the true state set left the "
                    "certified reach set**: the certificate is wrong there")
                   + (f"; certificate SDPs failed {fmt(fails)} times (counted, π*'s step unaffected)."
                      if fails else "; no certificate SDP failed."))
    reach = [a["reach_coverage"] for a in agg if a.get("reach_coverage") is not None]
    if reach:
        out.append(f"Against the real MuJoCo state the certified reach set held the next state in "
                   f"{min(reach):.0%}–{max(reach):.0%} of certified steps (it bounds μ_NN's prediction, "
                   "not the noise or the surrogate's error).")
    if none and none.get("state_set_coverage") is not None:
        unc = none.get("state_set_coverage_uncalibrated")
        out.append(f"Algorithm 1's calibrated state set held the real next state in "
                   f"{none['state_set_coverage']:.1%} of `none`'s steps (nominal 90 %)"
                   + ("" if unc is None else f"; the paper's uncalibrated set in {unc:.1%}") + ".")
    timed = [(a["solve_ms_median"], a["method"]) for a in agg if a["solve_ms_median"] is not None]
    if len(timed) > 1:
        (lo, mlo), (hi, mhi) = min(timed), max(timed)
        out.append(f"Per-step decision time (median): fastest `{mlo}` {fmt(lo)} ms, slowest `{mhi}` {fmt(hi)} ms.")
    if steps < task.episode.steps:
        out.append(f"Horizon shortened to {steps} of {task.episode.steps} steps "
                   f"({steps * task.episode.dt:g} s of {task.episode.steps * task.episode.dt:g} s).")
    return out


def online_effects(agg: list[dict]) -> list[str]:
    """What ``~online`` changes, computed from the pairs (online / fixed tracking error)."""
    ratios = [(o["method"], o["tracking_error_mean"] / f["tracking_error_mean"]) for o, f in online_pairs(agg)
              if f and f.get("tracking_error_mean") and o.get("tracking_error_mean") is not None]
    if not ratios:
        return []
    better = [m for m, r in ratios if r < 1]
    return [f"Learning online instead of using the `deploy` variant's fixed surrogates lowers the tracking "
            f"error for {len(better)} of {len(ratios)} methods ("
            + ", ".join(f"`{m}` {r:.3g}×" for m, r in ratios) + ")."]


def component_effects(agg: list[dict], key: str = "tracking_error_mean") -> list[str]:
    """Sentences re-derived from the factorial table: what +cmp and the horizon change,
    optimiser by optimiser (ratios of the same optimiser with and without the component)."""
    cells, opts, hs = _factorial_cells(agg)
    out = []

    def effect(pairs, what):
        ratios = [(o, b[key] / a[key]) for o, a, b in pairs
                  if a.get(key) not in (None, 0) and b.get(key) is not None]
        if not ratios:
            return
        better = [o for o, r in ratios if r < 1]
        best = min(ratios, key=lambda t: t[1])
        worst = max(ratios, key=lambda t: t[1])
        out.append(f"{what} lowers it for {len(better)} of {len(ratios)} optimisers "
                   f"(median ratio {np.median([r for _, r in ratios]):.2f}×; best `{best[0]}` "
                   f"{best[1]:.2f}×, worst `{worst[0]}` {worst[1]:.2f}×).")

    for h in hs:
        effect([(o, cells[(o, h, False)], cells[(o, h, True)]) for o in opts
                if (o, h, False) in cells and (o, h, True) in cells],
               f"Adding `+cmp` (eq. 12) at H={h}")
    for h in hs[1:]:
        effect([(o, cells[(o, 1, False)], cells[(o, h, False)]) for o in opts
                if (o, 1, False) in cells and (o, h, False) in cells],
               f"Looking ahead H={h} instead of 1 (without `+cmp`)")
    return out
