"""A paper claim checked against our results (:class:`Claim`), and the claims of the toy,
MNIST and class-to-image experiments, checked from their rows (the tabletop experiments
check their own and write each claim's sentence to ``results.json["claims"]``, which
:meth:`Claim.parse` reads back)."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

__all__ = ["Claim", "class_to_image_claims", "mnist_claims", "toy_claims", "untestable"]

#: how a claim's sentence names its verdict, after ``TEXT: ``; the first that matches wins
_VERDICTS = re.compile(
    r": (?P<verdict>does not hold|do not hold|holds|hold|fails|partly|direction only|"
    r"not testable)"
    r"(?P<rest>.*)$",
    re.S,
)


@dataclasses.dataclass(frozen=True)
class Claim:
    """One claim of the paper, judged on our results.

    Attributes:
        text: what is claimed (the paper's statement, as we test it).
        holds: True or False when decided; None when it is not (not testable here, or a
            direction without significance).
        why: the evidence: the numbers, the test and its p-value.
        sentence: the sentence an experiment wrote, when the claim was read back from one
            (:meth:`parse`); ``str(claim)`` returns it unchanged.
    """

    text: str
    holds: bool | None
    why: str = ""
    sentence: str = ""

    def __str__(self) -> str:
        if self.sentence:
            return self.sentence
        verdict = {True: "holds", False: "does not hold", None: "undecided"}[self.holds]
        return f"{self.text}: {verdict}: {self.why}" if self.why else f"{self.text}: {verdict}"

    @classmethod
    def judged(
        cls, text: str, holds: bool | None, verdict: str, why: str = "", *, sep: str = ": "
    ) -> Claim:
        """A claim decided by code (``holds``), written as ``TEXT: VERDICT<sep>WHY``. The
        sentence must read back (:meth:`parse`) as the same text and verdict, so what
        ``results.json`` keeps is never judged differently from what the code decided."""
        sentence = f"{text}: {verdict}{sep}{why}" if why else f"{text}: {verdict}"
        claim = cls(text, holds, why, sentence=sentence)
        back = cls.parse(sentence)
        if (back.text, back.holds) != (text, holds):
            raise ValueError(
                f"the claim {sentence!r} reads back as holds={back.holds!r} (text "
                f"{back.text!r}), not as decided (holds={holds!r})"
            )
        return claim

    @classmethod
    def parse(cls, sentence: str) -> Claim:
        """A claim from the sentence an experiment wrote (``TEXT: VERDICT[: WHY]``):
        "holds" is True, "does not hold" and "fails" False; "holds (not significant)",
        a partial "holds for k of n", "partly", "direction only", "not testable" or no
        verdict at all is undecided (``holds=None``)."""
        m = _VERDICTS.search(sentence)
        if m is None:
            return cls(sentence, None, sentence=sentence)
        verdict, rest = m["verdict"], m["rest"]
        qualifier = re.match(r" \([^)]*\)", rest)  # "holds (not significant): ..."
        if qualifier:
            verdict, rest = verdict + qualifier[0], rest[qualifier.end() :]
        holds = {"holds": True, "hold": True, "does not hold": False, "do not hold": False,
                 "fails": False}.get(m["verdict"])  # fmt: skip
        if "not significant" in verdict or re.match(r" (for|at) \d+ of \d+", rest):
            holds = None  # a direction without significance, or a partial "holds for 3 of 5"
        why = re.sub(r"^[:.]?\s*", "", rest)
        return cls(sentence[: m.start()], holds, why, sentence)


def untestable(why: str) -> Claim:
    """The claim a result cannot decide: ``not testable: WHY``."""
    return Claim("not testable", None, why, sentence=f"not testable: {why}")


def _rows(folder: Path) -> list[dict]:
    data = json.loads((folder / "results.json").read_text())
    return data["rows"] if isinstance(data, dict) else data


def _mean(values) -> float:
    values = list(values)
    return sum(values) / len(values)


def toy_claims(folder: Path) -> list[Claim]:
    rows = _rows(folder)
    oracle = {r["condition"]: r["value"] for r in rows if r["metric"] == "oracle_R_v"}
    learned: dict = {}
    for r in rows:
        if r["metric"] == "v_mse":
            learned.setdefault(r["condition"], []).append(r["value"])
    ed: dict = {}
    for r in rows:
        if r["metric"] == "conditional_energy_distance":
            ed.setdefault((r["condition"], r["fs"]), []).append(r["value"])
    order = [c for c in ("none", "group", "mode") if c in oracle]
    out = []
    if len(order) >= 2:
        r0 = [oracle[c][0] for c in order]
        l0 = [_mean(p[0] for p in learned[c]) for c in order]
        falls = all(a > b for a, b in zip(r0, r0[1:], strict=False)) and all(
            a > b for a, b in zip(l0, l0[1:], strict=False)
        )
        out.append(
            Claim(
                f"R_v(0) falls as the condition strengthens ({' > '.join(order)})",
                falls,
                "oracle "
                + ", ".join(f"{c} {v:.3f}" for c, v in zip(order, r0, strict=False))
                + "; learned "
                + ", ".join(f"{c} {v:.3f}" for c, v in zip(order, l0, strict=False)),
            )
        )
        rel = [abs(lv - ov) / ov for lv, ov in zip(l0, r0, strict=False)]
        out.append(
            Claim(
                "the learned v-MSE(0) follows the oracle (within 10%)",
                max(rel) <= 0.1,
                "relative gaps "
                + ", ".join(f"{c} {100 * g:.1f}%" for c, g in zip(order, rel, strict=False)),
            )
        )
        fss = sorted({fs for _, fs in ed})
        if len(fss) >= 2:
            gaps = [_mean(ed[(c, fss[0])]) - _mean(ed[(c, fss[-1])]) for c in order]
            shrinks = all(a > b for a, b in zip(gaps, gaps[1:], strict=False))
            out.append(
                Claim(
                    f"the one-step gap (energy distance fs={fss[0]} - fs={fss[-1]}) shrinks as "
                    "the condition resolves the target",
                    shrinks,
                    ", ".join(f"{c} {g:.3f}" for c, g in zip(order, gaps, strict=False)),
                )
            )
    return out or [untestable("the toy's results hold fewer than two conditions")]


def mnist_claims(folder: Path) -> list[Claim]:
    rows = _rows(folder)
    em = {}
    for r in rows:
        if r["metric"] == "exact_match":
            key = (r["schedule"], r["encoder_width"], r["decoder_depth"])
            em.setdefault(key, {})[r["fs"]] = r["value"]
    out = []
    widths = sorted({k[1] for k in em})
    top, depth = widths[-1], min(k[2] for k in em)
    base = {k[0]: v for k, v in em.items() if k[1] == top and k[2] == depth}
    uniform = base.get("uniform")
    for s, v in base.items():
        if s != "uniform" and uniform and 1 in v:
            out.append(
                Claim(
                    f"{s} beats uniform at fs=1 (exact match)",
                    v[1] > uniform[1],
                    f"{100 * v[1]:.1f}% vs {100 * uniform[1]:.1f}%",
                )
            )
    ab = {k: v for k, v in em.items() if k[2] == depth and k[0] != "uniform"}
    sched = [k[0] for k in ab if k[1] != top]
    if sched:
        s = sched[0]
        series = [(w, em[(s, w, depth)][1]) for w in widths if (s, w, depth) in em]
        mono = all(a[1] <= b[1] for a, b in zip(series, series[1:], strict=False))
        out.append(
            Claim(
                f"a weaker encoder degrades one-step ({s})",
                mono,
                ", ".join(f"width {w} {100 * v:.1f}%" for w, v in series),
            )
        )
        deep = [k for k in em if k[0] == s and k[1] == widths[0] and k[2] > depth]
        if deep:
            d, best = em[deep[0]][1], em[(s, top, depth)][1]
            out.append(
                Claim(
                    "a larger decoder does not compensate a weak encoder",
                    d < best,
                    f"width {widths[0]} with depth {deep[0][2]} {100 * d:.1f}% vs width {top} "
                    f"{100 * best:.1f}% at fs=1",
                )
            )
    return out or [untestable("no exact-match rows")]


def class_to_image_claims(folder: Path) -> list[Claim]:
    rows = _rows(folder)
    out = []
    for r in rows:
        if r["metric"] == "v_mse" and r["schedule"] == "uniform":
            v, t = r["value"], r["t"]
            k = min(range(len(v)), key=v.__getitem__)
            mid = 0.1 < t[k] < 0.9
            out.append(
                Claim(
                    "the uniform profile is U-shaped with its minimum mid-path",
                    mid,
                    f"minimum {v[k]:.1f} at t={t[k]:.2f}, {v[0]:.1f} at t=0, {v[-1]:.1f} at t=1",
                )
            )
    acc = {
        (r["schedule"], r["fs"]): r["value"] for r in rows if r["metric"] == "classifier_accuracy"
    }
    fss = sorted({fs for s, fs in acc if s == "uniform"})
    if len(fss) >= 2:
        a, b = acc[("uniform", fss[0])], acc[("uniform", fss[-1])]
        out.append(
            Claim(
                f"under uniform, one step is worse than {fss[-1]} (class accuracy)",
                a < b,
                f"{100 * a:.1f}% vs {100 * b:.1f}%",
            )
        )
    return out or [untestable("no uniform rows")]
