"""Evaluation on the 40 test scenes (SPEC section 5): `python -m zson_jax.evaluate run_dir=DIR [...]`.

The episode list is drawn from a fixed seed (default 0) with numpy, saved beside the results, and identical
for every model: per class group (unseen, seen) and room type, `episodes_per_room` episodes, each a test
scene drawn uniformly among those where some target of the group can be found, a target uniformly among
those, a start position and rotation uniformly, horizon 0. At most 100 actions (200 in living rooms);
actions are sampled from the policy, as in the paper.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from zson_jax import env as E
from zson_jax.errors import UserError, cli
from zson_jax.models import SSNet
from zson_jax.scenes import NUM_ACTIONS, NUM_ROT, SceneBank, pose_index
from zson_jax.vocab import ROOM_TYPES, TARGETS, Split

GROUPS = ("unseen", "seen")
MAX_STEPS = {"Kitchen": 100, "LivingRoom": 200, "Bedroom": 100, "Bathroom": 100}

# The paper's Table 1 (SR / SPL, percent): unseen L>=1, unseen L>=5, seen L>=1, seen L>=5.
PAPER = {
    "18_4": {"Random": (10.8, 2.1, 0.9, 0.3, 9.5, 3.3, 1.0, 0.4), "SSNet": (28.6, 9.0, 12.5, 5.6, 59.0, 19.7, 38.6, 18.3)},
    "14_8": {"Random": (8.2, 3.5, 0.5, 0.1, 8.9, 3.0, 0.5, 0.3), "SSNet": (21.5, 7.0, 13.0, 6.7, 59.3, 24.5, 35.2, 19.3)},
    "normal": {"SSNet": (None, None, None, None, 63.7, 22.8, 42.9, 21.3)},
}


def make_episodes(bank: SceneBank, split: Split, episodes_per_room: int = 250, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    rows = []
    target_id, target_ok = np.asarray(bank.target_id), np.asarray(bank.target_ok)
    for g, group in enumerate(GROUPS):
        for r, room in enumerate(ROOM_TYPES):
            names = split.group(group, room)
            if not names:
                continue
            ok = np.isin(target_id, [TARGETS.index(t) for t in names]) & target_ok
            scenes = np.flatnonzero(ok.any(1) & ~np.asarray(bank.is_train) & (np.asarray(bank.room) == r))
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


def make_evaluator(self_attention: bool, env_cfg: E.EnvConfig, random_policy: bool = False,
                   matmul_dtype: str = "float32"):
    """A jitted function (params, env_params, episodes, key) -> per-episode success and length."""
    model = SSNet(self_attention=self_attention, matmul_dtype=matmul_dtype)
    T = max(MAX_STEPS.values())
    kernel = E.use_kernel(env_cfg)

    def run(params, env_params, episodes, key):
        n = episodes["scene"].shape[0]
        state = jax.vmap(E.start_state, in_axes=(None, 0, 0, 0, 0, 0))(
            env_params, episodes["scene"], episodes["slot"], episodes["pos"], episodes["rot"], episodes["max_steps"])
        carry = SSNet.initial_carry(n)

        def body(c, _):
            state, carry, probs, active, success, length, key = c
            key, k = jax.random.split(key)
            obs = jax.vmap(E.observe, in_axes=(None, 0, 0, None))(env_params, state.pose, state.target, kernel)
            if random_policy:
                logits = jnp.zeros((n, NUM_ACTIONS))
            else:
                carry, logits, _ = model.apply(params, carry, obs, probs)
            action = jax.random.categorical(k, logits)
            new, _, term, trunc, succ = jax.vmap(E.transition, in_axes=(None, None, 0, 0))(
                env_cfg, env_params, state, action)
            state = jax.tree.map(lambda a, b: jnp.where(active, a, b), new, state)
            success = success | (active & succ)
            length = length + active
            active = active & ~(term | trunc)
            return (state, carry, jax.nn.softmax(logits), active, success, length, key), None

        init = (state, carry, jnp.zeros((n, NUM_ACTIONS)), jnp.ones(n, bool), jnp.zeros(n, bool),
                jnp.zeros(n, jnp.int32), key)
        (_, _, _, _, success, length, _), _ = jax.lax.scan(body, init, None, length=T)
        return success, length

    return jax.jit(run)


def metrics(episodes: dict, success: np.ndarray, length: np.ndarray, split: Split) -> dict:
    out = {"split": split.name, "unseen_classes": list(split.unseen)}
    S = np.asarray(success, float)
    L = episodes["L"].astype(float)
    spl = S * L / np.maximum(L, np.asarray(length, float))
    for g, group in enumerate(GROUPS):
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


def table(rows: dict, split_name: str) -> str:
    """Rows {label: eval dict}, laid out like the paper's Table 1 with the paper's rows beside them."""
    head = "| model | unseen L>=1 | unseen L>=5 | seen L>=1 | seen L>=5 |\n|---|---|---|---|---|"
    lines = [head]
    for label, res in rows.items():
        lines.append(f"| {label} | " + " | ".join(_cells(res)) + " |")
    for label, v in PAPER.get(split_name, {}).items():
        cells = [f"{v[i]} / {v[i + 1]}" if v[i] is not None else "-" for i in range(0, 8, 2)]
        lines.append(f"| {label} (paper) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def evaluate(params, self_attention, env_cfg, env_params, episodes, seed=0, random_policy=False,
             matmul_dtype="float32"):
    fn = make_evaluator(self_attention, env_cfg, random_policy, matmul_dtype)
    ep = {k: jnp.asarray(v) for k, v in episodes.items()}
    success, length = fn(params, env_params, ep, jax.random.key(seed))
    return np.asarray(success), np.asarray(length)


def save_episodes(path: Path, episodes: dict):
    path.write_text(json.dumps({k: v.tolist() for k, v in episodes.items()}))


@dataclasses.dataclass
class EvalConfig:
    run_dir: str = ""
    checkpoint: int = -1  # a checkpoint step; -1: the latest
    episodes_per_room: int = 250
    seed: int = 0  # fixes the episode list and the sampled actions


@cli
def main(argv) -> int:
    from zson_jax.config import TrainConfig, from_saved, parse_overrides
    from zson_jax.train import Checkpoints, Experiment, atomic_write

    ecfg = parse_overrides(EvalConfig, argv)
    run_dir = Path(ecfg.run_dir)
    if not ecfg.run_dir or not (run_dir / "config.json").exists():
        raise UserError(f"run_dir={ecfg.run_dir!r} is not a run directory (no config.json)")
    try:
        cfg = TrainConfig(**from_saved(json.loads((run_dir / "config.json").read_text())))
    except (TypeError, ValueError) as e:
        raise UserError(f"{run_dir / 'config.json'} is not a zson_jax training config: {e}")
    ex = Experiment(cfg)
    ckpt = Checkpoints(run_dir / "checkpoints")
    steps = ckpt.mngr.all_steps()
    if not steps:
        raise UserError(f"no checkpoint in {run_dir / 'checkpoints'}")
    if ecfg.checkpoint >= 0 and ecfg.checkpoint not in steps:
        raise UserError(f"checkpoint={ecfg.checkpoint} not found; available: {', '.join(map(str, steps))}")
    runner = jax.jit(ex.init)(jax.random.PRNGKey(cfg.seed), ex.hp, ex.env_params)
    step, runner, _ = ckpt.restore(runner, {"updates": 0, "episodes": 0, "env_steps": 0},
                                   ecfg.checkpoint if ecfg.checkpoint >= 0 else None)
    episodes = ex.episodes(ecfg.episodes_per_room, ecfg.seed)
    save_episodes(run_dir / "episodes.json", episodes)
    res = ex.evaluate(runner.params, episodes, seed=ecfg.seed)
    res["checkpoint"] = int(step)
    atomic_write(run_dir / "eval.json", json.dumps(res, indent=1))
    print(table({f"{cfg.model} (checkpoint {step})": res}, ex.split.name))
    return 0


if __name__ == "__main__":
    sys.exit(main())
