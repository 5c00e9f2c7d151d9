"""Evaluation on the 40 test scenes (SPEC section 5) or the validation scenes: the episode list, the evaluator,
the metrics and the Table-1 layout (the command is `python -m zson_jax.evaluate`).

The episode list is drawn from a fixed seed (default 0) with numpy, saved beside the results, and identical
for every model: per class group (unseen, seen) and room type, `episodes_per_room` episodes, each a scene of
the set (test, or val: vocab.VAL_SCENES) drawn uniformly among those where some target of the group can be found, a target uniformly among
those, a start position and rotation uniformly, horizon 0. At most 100 actions (200 in living rooms);
actions are sampled from the policy, as in the paper.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from zson_jax import env as E
from zson_jax import models
from zson_jax.actions import NUM_ACTIONS
from zson_jax.learning import model_env
from zson_jax.scenes import NUM_ROT, SceneBank, pose_index
from zson_jax.vocab import ROOM_TYPES, SCENE_SETS, TARGETS, Split

GROUPS = ("unseen", "seen")
MAX_STEPS = {"Kitchen": 100, "LivingRoom": 200, "Bedroom": 100, "Bathroom": 100}

# The paper's Tables 1 and 2 (SR / SPL, percent): unseen L>=1, unseen L>=5, seen L>=1, seen L>=5; keyed by the
# model labels of the registry.
PAPER = {
    "18_4": {"Random": (10.8, 2.1, 0.9, 0.3, 9.5, 3.3, 1.0, 0.4), "ZS-Baseline": (16.9, 8.7, 5.3, 3.1, 17.7, 8.3, 5.3, 2.6),
             "MJOLNIR-o": (20.7, 7.1, 10.6, 4.5, 51.9, 16.5, 33.0, 14.2),
             "SSNet": (28.6, 9.0, 12.5, 5.6, 59.0, 19.7, 38.6, 18.3)},
    "14_8": {"Random": (8.2, 3.5, 0.5, 0.1, 8.9, 3.0, 0.5, 0.3), "ZS-Baseline": (14.6, 4.9, 4.9, 2.8, 30.4, 9.7, 11.5, 5.2),
             "MJOLNIR-o": (12.3, 5.1, 6.0, 3.6, 52.7, 22.3, 26.8, 14.9),
             "SSNet": (21.5, 7.0, 13.0, 6.7, 59.3, 24.5, 35.2, 19.3)},
    "normal": {"ZS-Baseline": (None, None, None, None, 18.7, 7.9, 4.3, 2.3),
               "MJOLNIR-o": (None, None, None, None, 65.3, 21.1, 50.0, 20.9),
               "SSNet": (None, None, None, None, 63.7, 22.8, 42.9, 21.3)},
}


def scene_pool(bank: SceneBank, scenes: str = "test") -> np.ndarray:
    """(S,) bool: the bank's scenes of the set `scenes`: test, its test scenes; val, the last quarter (rounded up)
    of each room type's training scenes in the bank's order (for iTHOR, vocab.VAL_SCENES: FloorPlan 16-20 ...)."""
    if scenes not in SCENE_SETS:
        raise ValueError(f"scenes={scenes!r}")
    is_train, room = np.asarray(bank.is_train), np.asarray(bank.room)
    if scenes == "test":
        return ~is_train
    pool = np.zeros(len(is_train), bool)
    for r in range(len(ROOM_TYPES)):
        idx = np.flatnonzero(is_train & (room == r))
        pool[idx[len(idx) - -(-len(idx) // 4):]] = True
    return pool


def scenes_tag(scenes: str) -> str:
    """The file-name part of an evaluation on a scene set: '' for the test scenes, '_scenes=val' for val."""
    return "" if scenes == "test" else f"_scenes={scenes}"


def make_episodes(bank: SceneBank, split: Split, episodes_per_room: int = 250, seed: int = 0,
                  pool: np.ndarray | None = None) -> dict:
    """The episode list over the scenes `pool` ((S,) bool; default the test scenes). A room type without a scene
    of the pool where the group's targets can be found has no episodes (its row is absent from by_room)."""
    rng = np.random.default_rng(seed)
    pool = ~np.asarray(bank.is_train) if pool is None else np.asarray(pool)
    rows = []
    target_id, target_ok = np.asarray(bank.target_id), np.asarray(bank.target_ok)
    for g, group in enumerate(GROUPS):
        for r, room in enumerate(ROOM_TYPES):
            names = split.group(group, room)
            if not names:
                continue
            ok = np.isin(target_id, [TARGETS.index(t) for t in names]) & target_ok
            scenes = np.flatnonzero(ok.any(1) & pool & (np.asarray(bank.room) == r))
            if not len(scenes):
                continue
            for _ in range(episodes_per_room):
                s = rng.choice(scenes)
                slot = rng.choice(np.flatnonzero(ok[s]))
                pos = rng.integers(bank.num_positions[s])
                rot = rng.integers(NUM_ROT)
                rows.append((g, r, s, slot, pos, rot, MAX_STEPS[room]))
    a = np.array(rows, np.int32).reshape(-1, 7)
    ep = {k: a[:, i] for i, k in enumerate(("group", "room", "scene", "slot", "pos", "rot", "max_steps"))}
    pose = np.asarray(bank.pose_offset)[ep["scene"]] + pose_index(ep["pos"], ep["rot"], 0)
    ep["L"] = np.asarray(bank.L)[pose, ep["slot"]]
    return ep


ACTION_CHOICES = ("sampled", "greedy")  # the evaluator's actions: drawn from the policy (as released), or its argmax


@lru_cache(maxsize=None)
def make_evaluator(model: str, opts: models.ModelOptions, env_cfg: E.EnvConfig, trace: bool = False,
                   actions: str = "sampled"):
    """A jitted function (params, env_params, episodes, key) -> per-episode success and length, built (and
    compiled, per shape) once per model, options and environment config. `trace`: also each step's pose
    (before the action), action and reward, (T, n) each, zero past an episode's length (the same episodes and
    actions: python -m zson_jax.visualize draws them). `actions`: sampled from the policy, or greedy (its most probable action;
    the key then plays no part)."""
    if actions not in ACTION_CHOICES:
        raise ValueError(f"actions={actions!r}: expected one of {', '.join(ACTION_CHOICES)}")
    spec = models.get(model)
    net = spec.build(opts)
    ecfg = model_env(env_cfg, spec)
    T = max(MAX_STEPS.values())
    observe = jax.vmap(ecfg.observation, in_axes=(None, None, 0, 0))

    def run(params, env_params, episodes, key):
        n = episodes["scene"].shape[0]
        state = jax.vmap(E.start_state, in_axes=(None, 0, 0, 0, 0, 0))(
            env_params, episodes["scene"], episodes["slot"], episodes["pos"], episodes["rot"], episodes["max_steps"])
        ctx = env_params.extra
        prepared = net.apply(params, ctx, method="prepare")

        def body(c, _):
            state, carry, probs, active, success, length, key = c
            key, k = jax.random.split(key)
            obs = observe(ecfg, env_params, state.pose, state.target)
            carry, logits, _ = net.apply(params, carry, obs, probs, ctx, prepared)
            action = jnp.argmax(logits, -1) if actions == "greedy" else jax.random.categorical(k, logits)
            new, reward, term, trunc, succ = jax.vmap(E.transition, in_axes=(None, None, 0, 0))(
                ecfg, env_params, state, action)
            step = (state.pose, action, reward) if trace else None
            state = jax.tree.map(lambda a, b: jnp.where(active, a, b), new, state)
            success = success | (active & succ)
            length = length + active
            active = active & ~(term | trunc)
            return (state, carry, jax.nn.softmax(logits), active, success, length, key), step

        init = (state, spec.initial_carry(n), jnp.zeros((n, NUM_ACTIONS)), jnp.ones(n, bool), jnp.zeros(n, bool),
                jnp.zeros(n, jnp.int32), key)
        # The steps are those of a T-step scan, stopped once every episode has ended: the same key splits and
        # actions, so the same results, without the steps after the last episode (most of T for short lists).
        # The trace's entries past an episode's length stay zero (its readers stop at the length).
        rec = jax.eval_shape(lambda c: body(c, None)[1], init) if trace else None
        steps0 = jax.tree.map(lambda s: jnp.zeros((T, *s.shape), s.dtype), rec)

        def advance(c):
            t, inner, steps = c
            inner, step = body(inner, None)
            steps = jax.tree.map(lambda b, x: jax.lax.dynamic_update_index_in_dim(b, x, t, 0), steps, step)
            return t + 1, inner, steps

        def running(c):
            t, (_, _, _, active, _, _, _), _ = c
            return (t < T) & active.any()

        _, (_, _, _, _, success, length, _), steps = jax.lax.while_loop(
            running, advance, (jnp.zeros((), jnp.int32), init, steps0))
        return (success, length, steps) if trace else (success, length)

    return jax.jit(run)


def metrics(episodes: dict, success: np.ndarray, length: np.ndarray, split: Split, groups=GROUPS) -> dict:
    """eval.json's dict: per group (episodes["group"] indexes `groups`), SR and SPL over all episodes (L>=1), over
    those with L>=5, and per room type."""
    out = {"split": split.name, "unseen_classes": list(split.unseen)}
    S = np.asarray(success, float)
    L = episodes["L"].astype(float)
    spl = S * L / np.maximum(L, np.asarray(length, float))
    for g, group in enumerate(groups):
        m = episodes["group"] == g
        if not m.any():
            out[group] = None
            continue
        res = {}
        for key, sel in (("L>=1", m), ("L>=5", m & (L >= 5))):
            res[key] = {"SR": round(100 * S[sel].mean(), 2) if sel.any() else None,
                        "SPL": round(100 * spl[sel].mean(), 2) if sel.any() else None, "episodes": int(sel.sum())}
        res["by_room"] = {room: {"SR": round(100 * S[m & (episodes["room"] == r)].mean(), 2),
                                 "SPL": round(100 * spl[m & (episodes["room"] == r)].mean(), 2)}
                          for r, room in enumerate(ROOM_TYPES) if (m & (episodes["room"] == r)).any()}
        out[group] = res
    return out


def _cells(res):
    vals = []
    for group in GROUPS:
        for key in ("L>=1", "L>=5"):
            r = res.get(group) and res[group][key]
            vals.append(f"{r['SR']:.1f} / {r['SPL']:.1f}" if r and r["SR"] is not None else "-")
    return vals


def table(rows: dict, split_name: str, paper=("Random", "SSNet")) -> str:
    """Rows {label: eval dict}, laid out like the paper's Table 1 with the paper's rows of `paper` beside them."""
    head = "| model | unseen L>=1 | unseen L>=5 | seen L>=1 | seen L>=5 |\n|---|---|---|---|---|"
    lines = [head]
    for label, res in rows.items():
        lines.append(f"| {label} | " + " | ".join(_cells(res)) + " |")
    for label, v in PAPER.get(split_name, {}).items():
        if label not in paper:
            continue
        cells = [f"{v[i]} / {v[i + 1]}" if v[i] is not None else "-" for i in range(0, 8, 2)]
        lines.append(f"| {label} (paper) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def evaluate(params, model: str, opts: models.ModelOptions, env_cfg, env_params, episodes, seed=0, trace=False,
             actions="sampled"):
    """Per-episode success and length (numpy); with `trace`, also {"pose", "action", "reward"}: (T, n) each."""
    if not models.get(model).trainable:  # Random ignores the model options: one compiled evaluator serves all
        opts = models.ModelOptions(num_rows=opts.num_rows)
    fn = make_evaluator(model, opts, env_cfg, trace, actions)
    ep = jax.device_put(dict(episodes))  # no conversion program per new episode count, as jnp.asarray runs
    env_params = env_params.replace(vocab_episodes=False)  # its episodes seek the 22 targets: one program for all runs
    out = jax.device_get(fn(params, env_params, ep, jax.random.key(seed)))
    if trace:
        return np.asarray(out[0]), np.asarray(out[1]), dict(zip(("pose", "action", "reward"), map(np.asarray, out[2])))
    return np.asarray(out[0]), np.asarray(out[1])


def save_episodes(path: Path, episodes: dict):
    path.write_text(json.dumps({k: v.tolist() for k, v in episodes.items()}))
