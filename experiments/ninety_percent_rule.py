"""How often issue 12's 90% rule (a seed's final unseen SR at least 90% of its best evaluation during training)
holds by chance on a curve that neither rises nor falls: `python experiments/ninety_percent_rule.py [rate=0.2]
[evaluations=18] [episodes=1000]` prints the exact probability for evaluations that are independent binomial
rates of `episodes` episodes around one true `rate`; `python experiments/ninety_percent_rule.py DIR ...` reads
recorded studies (experiments/results/recipe_*) and prints, per seed and scene set, the evaluations' count, final,
best and their ratio, the mean of the second half of the curve, and that probability at this mean. Writes nothing.
Quoted in experiments/results/RECIPE_SUMMARY.md."""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np

from zson_jax.config import key_values
from zson_jax.errors import UserError, cli


def binomial_pmf(n: int, p: float) -> np.ndarray:
    k = np.arange(n + 1)
    logc = np.array([math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) for i in k])
    with np.errstate(divide="ignore"):
        return np.exp(logc + k * np.log(p) + (n - k) * np.log1p(-p))


def pass_probability(rate: float, evaluations: int, episodes: int, share: float = 0.9) -> float:
    """P(last >= share * max of all) for `evaluations` i.i.d. Binomial(episodes, rate) counts: the last one
    passes when every other is at most last / share (the last itself always is)."""
    pmf = binomial_pmf(episodes, rate)
    cdf = np.cumsum(pmf)
    # the largest count c with share * c <= x, i.e. floor(x / share), with a guard for float rounding
    top = np.minimum(np.floor(np.arange(episodes + 1) / share + 1e-9).astype(int), episodes)
    return float(np.sum(pmf * cdf[top] ** (evaluations - 1)))


def curves(study: Path):
    """Per seed and scene set, the unseen SRs of the evaluations during training, in order."""
    for seed_dir in sorted(study.glob("seed=*")):
        lines = [json.loads(ln) for ln in (seed_dir / "metrics.jsonl").read_text().splitlines() if ln.strip()]
        for key, scenes in (("eval_val", "val"), ("eval", "test")):
            pts = [ln[key]["unseen"] for ln in lines if key in ln]
            if pts:
                yield seed_dir.name, scenes, [p["SR"] for p in pts], pts[-1]["episodes"]


@dataclasses.dataclass
class FlatCurve:
    rate: float = 0.2  # the curve's true SR, between 0 and 1
    evaluations: int = 18  # evaluations during training
    episodes: int = 1000  # episodes per evaluation


def flat_curve(argv: list[str]) -> FlatCurve:
    """`rate= evaluations= episodes=` -> FlatCurve, through the project's key=value checks (unknown keys, --help)."""
    values = {}
    for key, text in key_values(FlatCurve, argv):
        kind = type(getattr(FlatCurve, key))
        try:
            values[key] = kind(text)
        except ValueError:
            raise UserError(f"{key}={text!r}: expected a value of type {kind.__name__}") from None
    c = FlatCurve(**values)
    if not (0 < c.rate < 1 and c.evaluations >= 1 and c.episodes >= 1):
        raise UserError(f"rate={c.rate} evaluations={c.evaluations} episodes={c.episodes}: out of range (0 < rate "
                        f"< 1, the counts at least 1)")
    return c


@cli
def main(argv: list[str]) -> int:
    dirs = [Path(a) for a in argv if Path(a).is_dir()]
    rest = [a for a in argv if not Path(a).is_dir()]
    if dirs and rest:
        raise UserError("pass study directories or rate= / evaluations= / episodes=, not both")
    for d in dirs:
        if not any(d.glob("seed=*/metrics.jsonl")):
            raise UserError(f"{d}: no seed=*/metrics.jsonl (a recorded study's directory)")
    if not dirs:
        c = flat_curve(rest)
        rate, k, n = c.rate, c.evaluations, c.episodes
        p = pass_probability(rate, k, n)
        print(f"a flat curve at {100 * rate:.1f}% SR, {k} evaluations of {n} episodes: the 90% rule holds with "
              f"probability {p:.3f} for one seed, {p ** 3:.3f} for three")
        return 0
    print("| study | seed | scenes | evaluations | final | best | final / best | mean of 2nd half | P(pass) if flat |")
    print("|---|---|---|---|---|---|---|---|---|")
    for d in dirs:
        for seed, scenes, sr, n in curves(d):
            half = float(np.mean(sr[len(sr) // 2:]))
            ratio = f"{sr[-1] / max(sr):.2f}" if max(sr) > 0 else "-"
            p = f"{pass_probability(half / 100, len(sr), n):.2f}" if 0 < half < 100 else "-"
            print(f"| {d.name} | {seed} | {scenes} | {len(sr)} | {sr[-1]:.1f} | {max(sr):.1f} | {ratio} | "
                  f"{half:.1f} | {p} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
