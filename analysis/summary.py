"""summary.json: the analysis as plain JSON (shape in docs/analysis.md; NaN and infinity become null)."""

from __future__ import annotations

import math
from typing import Any

from analysis.model import MIN_SEEDS, POWER, CriterionResult, EnvResult, SeedsNeeded, ThresholdAnalysis
from analysis.walk import open_p


def _num(x: float | None) -> float | None:
    """JSON has no NaN or inf: those become null."""
    return None if x is None or not math.isfinite(x) else float(x)


def above_max(needed: SeedsNeeded | int | None, max_seeds: int | None) -> bool | None:
    """Whether a seeds-needed figure exceeds the plan's maximum (a figure of None, beyond the cap, does);
    None when the maximum is not known or there is no figure."""
    if max_seeds is None or needed is None:
        return None
    n = needed.n if isinstance(needed, SeedsNeeded) else needed
    return n is None or n > max_seeds


def criterion_summary(c: CriterionResult, max_seeds: int | None = None) -> dict[str, Any]:
    return {
        "verdict": c.verdict.value, "estimate": _num(c.estimate), "ci": [_num(c.ci_low), _num(c.ci_high)],
        "margin": _num(c.margin), "seeds": [c.n_p, c.n_baseline],
        "seeds_needed": c.seeds_needed.n if c.seeds_needed else None,
        "seeds_needed_note": c.seeds_needed.note if c.seeds_needed else None,
        "seeds_needed_design": c.seeds_design.n if c.seeds_design else None,
        "seeds_needed_design_note": c.seeds_design.note if c.seeds_design else None,
        "seeds_needed_above_max": above_max(c.seeds_design, max_seeds),
        "window": c.window, "scale": c.scale, "harm": c.harm.value,
        "sd": [_num(c.sd_p), _num(c.sd_baseline)], "sd_floor": _num(c.sd_floor), "df": _num(c.df),
        "p_value_different": _num(c.p_value), "different_holm": c.different_holm,
        "values_per_seed": {"p": list(c.values_p), "baseline": list(c.values_baseline)},
        "note": c.note or None,
    }


def env_summary(env: EnvResult) -> dict[str, Any]:
    verdicts: dict[str, dict[str, Any]] = {}
    for (p, metric), v in env.verdicts.items():
        verdicts.setdefault(f"{p:g}", {})[metric] = {
            "verdict": v.verdict.value, "criterion": v.deciding.name, "estimate": _num(v.estimate),
            "ci": [_num(v.ci[0]), _num(v.ci[1])], "margin": _num(v.margin), "seeds": list(v.seeds),
            "seeds_needed": v.seeds_needed, "seeds_needed_design": v.seeds_design,
            "criteria": {c.name: criterion_summary(c, env.max_seeds) for c in v.criteria},
        }
    return {
        "p_star": env.p_star, "p_different": env.p_different,
        "p_different_unadjusted": env.p_different_unadjusted, "holm_family": env.holm_family,
        "stop_reason": env.stop_reason,
        "stop": None if env.stop_p is None else {
            "p": env.stop_p, "verdict": env.stop_verdict.value if env.stop_verdict else None,
            "metric": env.stop_metric, "criterion": env.stop_criterion},
        "per_metric": {m: {"p_star": w.p_star, "stop_reason": w.stop_reason,
                           "stop": None if w.stop_p is None else {
                               "p": w.stop_p, "verdict": w.stop_verdict.value if w.stop_verdict else None,
                               "criterion": w.stop_criterion}}
                       for m, w in env.per_metric.items()},
        "kl_estimate": env.kl_estimate, "max_seeds": env.max_seeds,
        "non_monotone": list(env.non_monotone), "open_p": list(open_p(env)),
        "paper_p_star": env.paper_p_star,
        "seeds": {f"{p:g}": n for p, n in sorted(env.n_seeds.items(), reverse=True)},
        "random_return": env.facts.random_return, "random_return_source": env.facts.source,
        "return_range": None if env.facts.return_range is None else list(env.facts.return_range),
        "action_dims": env.facts.action_dims, "budget_env_steps": env.budget,
        "windows": {name: (None if span is None else [span.start, span.end]) for name, span in env.windows.items()},
        "learning_target_return": _num(env.learning_target),
        "diverged": [{"p": d.p, "seed": d.seed, "last_env_steps": d.last_env_steps} for d in env.diverged],
        "notes": list(env.notes),
        "verdicts": verdicts,
    }


def analysis_summary(analysis: ThresholdAnalysis, experiment: str) -> dict[str, Any]:
    """The content of summary.json."""
    spending = {} if analysis.nominal_alpha is None else {
        "spending": analysis.spending, "look_fractions": list(analysis.look_fractions)}
    return {**spending,
        "experiment": experiment,
        "alpha": analysis.alpha,
        "looks": analysis.looks,
        "alpha_per_look": analysis.alpha_per_look,
        "ci_level": analysis.ci_level,
        "min_seeds": MIN_SEEDS,
        "power": POWER,
        "kl_estimate": analysis.kl_estimate,
        "margins": analysis.margins.to_dict(),
        "windows": {"final_fraction": analysis.windows.final_fraction,
                    "tail_fraction": analysis.windows.tail_fraction,
                    "learning_level": analysis.windows.learning_level,
                    "min_values": analysis.windows.min_values},
        "envs": {env_id: env_summary(env) for env_id, env in analysis.envs.items()},
    }
