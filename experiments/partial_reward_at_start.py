"""How much of the partial reward's guidance is used up at the start pose, by detection range: `python
experiments/partial_reward_at_start.py [SPLIT] [D ...]` (default 18_4, 1.5 and 100 m). Per seen target of the
split in each training scene and every pose of the scene as a start: the largest cosine to the target among the
detected classes other than the target's own (the partial reward's CS before the target is seen), as a mean, as a
share of the scene's largest, and how often the scene's largest is already in view. Reads the scene banks (cached
per distance); writes nothing (docs/training.md, `detect_distance`)."""

from __future__ import annotations

import sys

import numpy as np

from zson_jax.embeddings import cosine_matrix
from zson_jax.errors import UserError, cli
from zson_jax.scenes import load_bank
from zson_jax.vocab import TARGETS, VOCAB, parse_split


def start_share(bank, split, cos):
    keep = np.zeros(len(VOCAB), bool)
    keep[list(split.rows)] = True
    mean, share, full = [], [], []
    for s in np.flatnonzero(bank.is_train):
        cls = bank.det_class[bank.pose_offset[s]:bank.pose_offset[s] + bank.num_poses[s]]
        c = np.maximum(cls, 0)
        for slot, t in enumerate(bank.target_id[s]):
            if t < 0 or not bank.target_ok[s, slot] or TARGETS[t] in split.unseen:
                continue
            other = cos[:, t] < 0.999  # the target's own row apart (and the few classes with its very vector)
            cs = np.where((cls >= 0) & keep[c] & other[c], cos[c, t], 0.0).max(axis=1)
            best = cs.max()
            if best <= 0:
                continue
            mean.append(cs.mean())
            share.append((cs / best).mean())
            full.append((cs >= best - 1e-6).mean())
    return np.mean(mean), np.mean(share), np.mean(full)


@cli
def main(argv):
    split = parse_split(argv[0] if argv else "18_4")
    try:
        distances = [float(a) for a in argv[1:]] or [1.5, 100.0]
    except ValueError:
        raise UserError(f"distances must be numbers of metres, got {' '.join(argv[1:])!r}") from None
    if not all(np.isfinite(d) and d > 0 for d in distances):
        raise UserError(f"distances must be positive and finite metres, got {' '.join(argv[1:])!r}")
    cos = cosine_matrix()
    print(f"split {split.name}, training scenes, every pose as a start, seen targets:")
    print("| detect_distance | largest other cosine in view | share of the scene's largest "
          "| the scene's largest in view |")
    print("|---|---|---|---|")
    for d in distances:
        bank, _ = load_bank(detect_distance=d)
        m, s, f = start_share(bank, split, cos)
        print(f"| {d:g} m | {m:.3f} | {s:.3f} | {f:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
