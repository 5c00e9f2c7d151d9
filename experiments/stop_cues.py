"""How much the input says about an unseen target being in view: `python experiments/stop_cues.py [SPLIT]`
(default 18_4). The stop for a target without a row of its own can only read the other rows; this measures the
plainest such cue, the largest cosine to the target among the classes in view, over every pose of a scene, as
a detector of "the target is in view" (the success test). Two cases: the split's seen targets in the training
scenes with their own row taken out, which is what the hidden training episodes (hide_target) show the policy,
and the split's unseen targets (no row in the input) in the validation scenes and in the test scenes, which is
what evaluation asks. Per case: the share of poses with the target in view (the base rate), the area under the
ROC curve of the cue (0.5: it says nothing), and the share in view among the poses whose cue is at or above the
case's 95th and 99th percentile (ties at the threshold included: what a stop on the cue alone would get). Reads the packaged scene bank; writes nothing
(RECIPE_SUMMARY.md, thirteenth session)."""

from __future__ import annotations

import sys

import numpy as np

from zson_jax.embeddings import cosine_matrix
from zson_jax.errors import cli
from zson_jax.evaluation import scene_pool
from zson_jax.scenes import load_bank
from zson_jax.vocab import TARGETS, parse_split


def auc(score: np.ndarray, y: np.ndarray) -> float:
    """Area under the ROC curve, ties counted half (the Mann-Whitney statistic)."""
    order = np.argsort(score, kind="mergesort")
    s = score[order]
    ranks = np.empty(len(s))
    starts = np.r_[0, np.flatnonzero(np.diff(s)) + 1]
    ends = np.r_[starts[1:], len(s)]
    for a, b in zip(starts, ends):  # a group of equal scores shares its mean rank
        ranks[a:b] = (a + b + 1) / 2
    r = np.empty(len(s))
    r[order] = ranks
    pos = y.astype(bool)
    n1, n0 = pos.sum(), (~pos).sum()
    return float((r[pos].sum() - n1 * (n1 + 1) / 2) / (n1 * n0)) if n1 and n0 else float("nan")


def cues(bank, split, cos, scenes: np.ndarray, unseen: bool):
    """Per (scene, target) pair of the case, every pose: the cue and whether the target is in view."""
    keep = np.zeros(cos.shape[0], bool)
    keep[list(split.rows)] = True
    score, label, names = [], [], []
    for s in np.flatnonzero(scenes):
        a, n = bank.pose_offset[s], bank.num_poses[s]
        cls = bank.det_class[a:a + n]
        c = np.maximum(cls, 0)
        for slot, t in enumerate(bank.target_id[s]):
            if t < 0 or not bank.target_ok[s, slot] or (TARGETS[t] in split.unseen) != unseen:
                continue
            other = cos[:, t] < 0.999  # the target's own row out (and any class with its very vector)
            cs = np.where((cls >= 0) & keep[c] & other[c], cos[c, t], 0.0).max(axis=1)
            score.append(cs)
            label.append((bank.success[a:a + n] >> t) & 1)
            names.append(np.full(n, t))
    if not score:
        return None
    return np.concatenate(score), np.concatenate(label), np.concatenate(names)


def row(name, score, y):
    top = lambda q: y[score >= np.quantile(score, 1 - q)].mean()  # noqa: E731
    return (f"| {name} | {len(y):,} | {100 * y.mean():.1f}% | {auc(score, y):.3f} | {100 * top(0.05):.1f}% "
            f"| {100 * top(0.01):.1f}% |")


@cli
def main(argv):
    split = parse_split(argv[0] if argv else "18_4")
    bank, _ = load_bank()
    cos = cosine_matrix()
    val = scene_pool(bank, "val")
    train = np.asarray(bank.is_train) & ~val
    print(f"split {split.name}: the largest cosine to the target among the classes in view, as a detector of the "
          f"target in view, every pose")
    print("| case | poses | target in view | AUC | in view at the cue's top 5% | at its top 1% |")
    print("|---|---|---|---|---|---|")
    cases = [("seen targets, own row out, training scenes (the hidden episodes)", train, False),
             ("unseen targets, validation scenes", val, True),
             ("unseen targets, test scenes", ~np.asarray(bank.is_train), True)]
    for name, scenes, unseen in cases:
        got = cues(bank, split, cos, scenes, unseen)
        if got is None:  # the normal split has no unseen targets
            print(f"| {name} | 0 | - | - | - | - |")
            continue
        score, y, t = got
        print(row(name, score, y))
        if unseen:
            for k in np.unique(t):
                m = t == k
                print(row(f"  {TARGETS[k]}", score[m], y[m]))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
