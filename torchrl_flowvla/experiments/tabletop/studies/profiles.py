"""Velocity-profile comparison (the paper's velocity-field diagnostics figure) and the
one-step readiness table (ours, not the paper's).

- The held-out fixed-time v-MSE profiles of the tabletop policies beside the class-to-image
  profile, in the paper's coordinate ``t`` (``t = 0`` noise), OpenPI's ``tau = 1 - t`` on a
  second axis.
- **One-step readiness** of every recipe: ``R = v(t=0) / min_t v(t)`` and ``argmin_t``. A
  profile whose minimum sits at the noise end (``R = 1``) is the strong-condition signature.
  Beside it, each recipe's one-step gap (fs=1 against its many-step decoder, in its own
  metric), and whether ``R`` predicts the tabletop success gap (Spearman's rank correlation).

Reads cached results only, training nothing: the schedule and horizon studies' policies
(a policy not trained yet is listed as such) and the toy, MNIST and class-to-image recipes' ``results.json`` under
``<root>/<name>/<preset>`` (a recipe not run yet is listed as such).
"""

from __future__ import annotations

import json
from pathlib import Path

from omegaconf import DictConfig

from torchrl_flowvla.components import schedule_spec
from torchrl_flowvla.experiments.claims import Claim
from torchrl_flowvla.io import result_row, save_figure

from .policies import Ledger, cached_run, long_policy, schedule_study_policy, trained_H

#: the quality metric whose fs=1 against many-step gap each recipe reports
GAP_METRIC = {
    "toy_ring": "mode_hit_rate",
    "mnist_image_to_text": "exact_match",
    "class_to_image": "classifier_accuracy",
}


def validate(cfg: DictConfig) -> None:
    bad = [r for r in cfg.profiles.recipes if r not in GAP_METRIC]
    if bad:
        raise ValueError(
            f"profiles.recipes names unknown recipes {bad}; known: {sorted(GAP_METRIC)}"
        )


def readiness(t: list[float], v: list[float]) -> tuple[float, float]:
    """``(v(t=0) / min v, argmin t)`` of a profile sampled at ``t`` (``t[0] = 0``)."""
    k = min(range(len(v)), key=v.__getitem__)
    return float(v[0] / v[k]), float(t[k])


def tabletop_profiles(cfg: DictConfig, ledger: Ledger) -> list[dict]:
    """Profiles of the schedule study's H10 policies and the horizon study's, with their
    fs=1 - fs=10 success gap where the study evaluated them."""
    h10 = [schedule_study_policy(cfg, s) for s in cfg.replan.schedules]
    specs = [(f"H{trained_H(p)} {p.schedule}", p) for p in h10]
    specs += [
        (f"H{int(H)} {schedule_spec(s)} ({cfg.long.suite})", long_policy(cfg, s, int(H)))
        for H in cfg.horizon.H
        for s in cfg.horizon.schedules
    ]
    dirs = [cached_run(cfg, s) for _, s in specs]  # read-only: trains nothing
    ledger.add_policies(dirs)
    H = trained_H(specs[0][1]) if specs else 10
    gaps = {**success_gaps(Path(cfg.schedules_dir) / "results.json", f"H{H} "), **horizon_gaps(cfg)}
    out = []
    for (name, _), d in zip(specs, dirs, strict=True):
        if d is None:
            out.append({"recipe": f"tabletop {name}", "family": "tabletop", "missing": True})
            continue
        rows = [
            r
            for r in json.loads((d / "results.json").read_text())["rows"]
            if r["metric"] == "heldout_v_mse"
        ]
        t, v = [r["t"] for r in rows], [r["value"] for r in rows]
        out.append(
            {
                "recipe": f"tabletop {name}",
                "family": "tabletop",
                "t": t,
                "v": v,
                "gap": gaps.get(name),
                "gap_metric": "success",
            }
        )
    return out


def success_gaps(path: Path, prefix: str, suffix: str = "") -> dict:
    """``{prefix + schedule + suffix: fs=1 - fs=10 success (all suites)}`` from a results.json."""
    if not path.exists():
        return {}
    rows = [
        r
        for r in json.loads(path.read_text())["rows"]
        if r["metric"] == "success" and r["suite"] == "all"
    ]
    by = {(r["schedule"], r["fs"]): r["value"] for r in rows}
    return {
        prefix + s + suffix: by[(s, 1)] - by[(s, 10)] for (s, fs) in by if fs == 1 and (s, 10) in by
    }


def horizon_gaps(cfg: DictConfig) -> dict:
    path = Path(cfg.root) / "tabletop_horizon" / cfg.preset_name / "results.json"
    if not path.exists():
        return {}
    rows = [
        r
        for r in json.loads(path.read_text())["rows"]
        if r["metric"] == "success" and r["suite"] == "all"
    ]
    by = {
        (r["schedule"], r["fs"]): r["value"] for r in rows
    }  # schedule holds the recipe "H20 uniform"
    return {
        f"{recipe} ({cfg.long.suite})": by[(recipe, 1)] - by[(recipe, 10)]
        for (recipe, fs) in by
        if fs == 1 and (recipe, 10) in by
    }


def other_profiles(cfg: DictConfig) -> tuple[list[dict], list[str]]:
    """The toy's, MNIST's and class-to-image's learned profiles (mean over seeds) and each
    one's fs=1 gap against its largest fs, from their results.json."""
    out, missing = [], []
    for name in cfg.profiles.recipes:
        path = Path(cfg.root) / name / cfg.preset_name / "results.json"
        if not path.exists():
            missing.append(f"{name} (no {path}: run it first)")
            continue
        rows = json.loads(path.read_text())["rows"]
        group = lambda r: tuple(  # noqa: E731
            (k, str(r[k]))
            for k in ("condition", "schedule", "encoder_width", "decoder_depth", "roles", "dataset")
            if k in r
        )
        profiles: dict = {}
        for r in rows:
            if r["metric"] == "v_mse":
                profiles.setdefault(group(r), []).append((r["t"], r["value"]))
        quality: dict = {}
        for r in rows:
            if r["metric"] == GAP_METRIC[name] and r.get("fs") is not None:
                quality.setdefault(group(r), {}).setdefault(int(r["fs"]), []).append(
                    float(r["value"])
                )
        for key, curves in profiles.items():
            t = curves[0][0]
            v = [sum(c[1][i] for c in curves) / len(curves) for i in range(len(t))]
            q = quality.get(key, {})
            gap = None
            if 1 in q and len(q) > 1:
                hi = max(q)
                gap = sum(q[1]) / len(q[1]) - sum(q[hi]) / len(q[hi])
            label = ", ".join(f"{k}={v_}" for k, v_ in key if k != "roles")  # roles: bookkeeping
            out.append(
                {
                    "recipe": f"{name} {label}",
                    "family": name,
                    "t": t,
                    "v": v,
                    "gap": gap,
                    "gap_metric": f"{GAP_METRIC[name]} fs=1 - fs={max(q) if q else '?'}",
                }
            )
    return out, missing


def spearman(xs: list[float], ys: list[float]) -> float | None:
    """Spearman's rank correlation with average ranks for ties; None for fewer than 3
    points or a constant variable."""
    if len(xs) < 3:
        return None

    def ranks(a):
        order = sorted(range(len(a)), key=a.__getitem__)
        r = [0.0] * len(a)
        k = 0
        while k < len(order):
            j = k
            while j + 1 < len(order) and a[order[j + 1]] == a[order[k]]:
                j += 1
            for m in range(k, j + 1):
                r[order[m]] = (k + j) / 2
            k = j + 1
        return r

    rx, ry = ranks(xs), ranks(ys)
    mx, my = sum(rx) / len(rx), sum(ry) / len(ry)
    num = sum((a - mx) * (b - my) for a, b in zip(rx, ry, strict=True))
    den = (sum((a - mx) ** 2 for a in rx) * sum((b - my) ** 2 for b in ry)) ** 0.5
    return num / den if den > 1e-12 else None


def predicts(table: list[dict], key: str, name: str) -> str:
    """Whether ``key`` of the profiles orders the tabletop recipes' one-step gaps."""
    rho = spearman([p[key] for p in table], [p["gap"] for p in table])
    if rho is None:
        values = sorted({round(p[key], 2) for p in table})
        return (
            f"not testable: {len(table)} tabletop recipes with a gap, and {name} takes "
            f"{'one value' if len(values) == 1 else 'too few values'} ({values})"
        )
    trend = (
        "goes with a larger one-step advantage"
        if rho > 0.3
        else "goes with a smaller one-step advantage"
        if rho < -0.3
        else "does not clearly order the gap"
    )
    return (
        f"Spearman rho({name}, fs=1 - fs=10 success) over {len(table)} tabletop recipes = "
        f"{rho:+.2f}: a larger {name} {trend}"
    )


def run(cfg: DictConfig, run, ledger: Ledger) -> dict:
    profiles = tabletop_profiles(cfg, ledger)
    missing = [f"{p['recipe']} (not trained yet)" for p in profiles if p.get("missing")]
    profiles = [p for p in profiles if not p.get("missing")]
    others, not_run = other_profiles(cfg)
    profiles += others
    missing += not_run
    for p in profiles:
        p["R"], p["t_min"] = readiness(p["t"], p["v"])
        p["rise"] = float(p["v"][0] / p["v"][-1])
    plot(profiles, Path(cfg.out_dir) / "figure_profiles.png")
    lines = [
        "| recipe | R = v(0) / min v | argmin t | v(0) / v(1) | one-step gap | gap metric |",
        "|---|---|---|---|---|---|",
    ]
    for p in profiles:
        gap = "-" if p["gap"] is None else f"{100 * p['gap']:+.1f}"
        lines.append(
            f"| {p['recipe']} | {p['R']:.2f} | {p['t_min']:.2f} | {p['rise']:.3f} | {gap} | "
            f"{p['gap_metric']} |"
        )
    table = [p for p in profiles if p["family"] == "tabletop" and p["gap"] is not None]
    verdict = predicts(table, "R", "R")
    contrast_verdict = predicts(table, "rise", "v(0)/v(1)")
    families = {}
    for p in profiles:
        families.setdefault(p["family"], []).append(p)
    contrast = "; ".join(
        f"{f}: median R {sorted(x['R'] for x in ps)[len(ps) // 2]:.2f}, argmin t in "
        f"[{min(x['t_min'] for x in ps):.2f}, {max(x['t_min'] for x in ps):.2f}]"
        for f, ps in families.items()
    )
    readiness_claim = (
        f"ours: one-step readiness predicts the one-step gap: {verdict}; the profile's rise "
        f"v(0)/v(1) (secondary): {contrast_verdict}"
    )
    claims = [
        Claim.judged(
            "the tabletop (VLA) profiles rise toward data with their minimum at the noise end, "
            "the class-to-image one is lowest mid-path (the paper's figure)",
            *profile_claim(families),
        ),
        Claim.parse(readiness_claim),  # Spearman's rho described, no threshold: undecided
        Claim.judged(
            "ours, across every recipe with a gap (each in its own metric)", *across(profiles)
        ),
    ]
    summary = [
        f"# tabletop_profiles: velocity profiles and one-step readiness, preset `{run.preset}`",
        "",
        "Held-out fixed-time v-MSE, paper coordinate t (t=0 noise; OpenPI's tau = 1 - t). "
        "R = v(t=0) / min_t v(t): 1 when the minimum is at the noise end. The tabletop "
        "policies are all the cpu size (the largest trained here); the paper preset's larger "
        "policy needs a GPU.",
        "",
        *lines,
        "",
        f"Per family: {contrast}.",
        *([f"Not run yet: {', '.join(missing)}."] if missing else []),
        "",
        "## The paper's claims at this scale",
        "",
        *[f"- {c}" for c in claims],
    ]
    rows = [
        result_row(
            "tabletop_profiles",
            "readiness",
            p["R"],
            recipe=p["recipe"],
            t_min=p["t_min"],
            gap=p["gap"],
            fs=None,
            r=None,
            H=None,
            schedule=None,
            seed=None,
        )
        for p in profiles
    ]
    return {"rows": rows, "claims": claims, "summary": summary}


def across(profiles: list[dict], threshold: float = 1.05) -> tuple[bool | None, str, str]:
    """Whether R above ``threshold`` (the minimum away from the noise end) goes with a
    one-step deficit (fs=1 below the many-step decoder) across all recipes:
    ``(holds, verdict, why)``."""
    with_gap = [p for p in profiles if p["gap"] is not None]
    high = [p for p in with_gap if p["R"] > threshold]
    low = [p for p in with_gap if p["R"] <= threshold]
    if not high or not low:
        return None, "not testable", f"every recipe has R {'>' if high else '<='} {threshold}"
    deficit_high = sum(p["gap"] < 0 for p in high)
    deficit_low = sum(p["gap"] < 0 for p in low)
    holds = deficit_high == len(high) and deficit_low < len(low)
    return (
        holds,
        "holds" if holds else "does not hold",
        f"R > {threshold} goes with a one-step deficit in {deficit_high} of {len(high)} recipes ("
        + ", ".join(f"{p['recipe']} {100 * p['gap']:+.1f}" for p in high)
        + f"); R <= {threshold} in {deficit_low} of {len(low)}",
    )


def profile_claim(families: dict) -> tuple[bool | None, str, str]:
    """The paper's figure: ``(holds, verdict, why)``; "partly" is undecided."""
    tab = families.get("tabletop", [])
    c2i = [p for p in families.get("class_to_image", []) if "schedule=uniform" in p["recipe"]]
    if not tab or not c2i:
        return None, "not testable", "no class-to-image profile" if tab else "no tabletop profile"
    tab_ok = sum(p["t_min"] <= 0.1 for p in tab)
    c2i_mid = sum(0.1 < p["t_min"] < 0.9 for p in c2i)  # under uniform (pure noise sees t=0 only)
    holds = tab_ok == len(tab) and c2i_mid == len(c2i)
    return (
        True if holds else None,
        "holds" if holds else "partly",
        f"{tab_ok} of {len(tab)} tabletop minima at t <= 0.1; "
        f"{c2i_mid} of {len(c2i)} class-to-image minima mid-path",
    )


_SHORT = (
    ("tabletop ", ""),
    ("mnist_image_to_text ", "MNIST "),
    ("class_to_image ", "class-to-image "),
    ("toy_ring ", "toy "),
    ("schedule=", ""),
    ("condition=", "condition "),
    ("encoder_width=", "encoder "),
    ("decoder_depth=", "decoder depth "),
    (", dataset=mnist", ""),
)


def _short(recipe: str) -> str:
    """A legend label: the recipe name without the table's key=value spelling."""
    for old, new in _SHORT:
        recipe = recipe.replace(old, new)
    return recipe


def plot(profiles: list[dict], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = [
        ("tabletop VLA policies", [p for p in profiles if p["family"] == "tabletop"]),
        ("toy, MNIST, class-to-image", [p for p in profiles if p["family"] != "tabletop"]),
    ]
    # Colour by curve within a panel, line style by family (tab10 repeats after ten curves);
    # each panel's legend sits below it so that it hides no curve.
    styles = {"toy_ring": ":", "mnist_image_to_text": "--", "class_to_image": "-."}
    ncols = (2, 1)
    rows = max(-(-len(ps) // n) for (_, ps), n in zip(groups, ncols, strict=True))
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8 + 0.12 * rows), sharey=True)
    for ax, (title, ps), ncol in zip(axes, groups, ncols, strict=True):
        colours = plt.get_cmap("tab20")
        for i, p in enumerate(ps):
            m = min(p["v"])
            ax.plot(
                p["t"],
                [v / m for v in p["v"]],
                lw=1.3,
                color=colours(i % 20),
                ls=styles.get(p["family"], "-"),
                label=_short(p["recipe"]),
            )
        ax.axvspan(0, 0.05, color="orange", alpha=0.15)
        ax.set_yscale("log")
        ax.set_xlabel("paper time t (0 = noise, 1 = data)")
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
        top = ax.secondary_xaxis("top", functions=(lambda t: 1 - t, lambda tau: 1 - tau))
        top.set_xlabel("OpenPI tau = 1 - t", fontsize=8)
        ax.legend(
            fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.24), ncol=ncol, frameon=False
        )
    axes[0].set_ylabel("held-out v-MSE / its minimum")
    fig.tight_layout()
    out = save_figure(fig, path, dpi=120)
    plt.close(fig)
    return out
