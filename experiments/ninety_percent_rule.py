"""How often issue 12's 90% rule (a seed's final unseen SR at least 90% of its best evaluation during training)
holds by chance on a curve that neither rises nor falls: `python experiments/ninety_percent_rule.py [rate=0.2]
[evaluations=18] [episodes=1000]` prints the exact probability for evaluations that are independent binomial
rates of `episodes` episodes around one true `rate`; `python experiments/ninety_percent_rule.py DIR ...` reads
recorded studies (experiments/results/recipe_*) and prints, per seed and scene set, the evaluations' count, final,
best and their ratio, the mean of the second half of the curve, and that probability at this mean. Writes nothing.
Quoted in experiments/results/RECIPE_SUMMARY.md."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np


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


def main(argv: list[str]) -> int:
    kv = dict(a.split("=", 1) for a in argv if "=" in a and not Path(a).exists())
    dirs = [Path(a) for a in argv if Path(a).exists()]
    if not dirs:
        rate, k, n = float(kv.get("rate", 0.2)), int(kv.get("evaluations", 18)), int(kv.get("episodes", 1000))
        p = pass_probability(rate, k, n)
        print(f"a flat curve at {100 * rate:.1f}% SR, {k} evaluations of {n} episodes: the 90% rule holds with "
              f"probability {p:.3f} for one seed, {p ** 3:.3f} for three")
        return 0
    print("| study | seed | scenes | evaluations | final | best | final / best | mean of 2nd half | P(pass) if flat |")
    print("|---|---|---|---|---|---|---|---|---|")
    for d in dirs:
        for seed, scenes, sr, n in curves(d):
            half = float(np.mean(sr[len(sr) // 2:]))
            p = pass_probability(half / 100, len(sr), n)
            print(f"| {d.name} | {seed} | {scenes} | {len(sr)} | {sr[-1]:.1f} | {max(sr):.1f} | "
                  f"{sr[-1] / max(sr):.2f} | {half:.1f} | {p:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
