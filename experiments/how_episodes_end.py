"""How a trained run's evaluation episodes end: `python experiments/how_episodes_end.py run_dir=DIR [scenes=val]
[episodes_per_room=250] [checkpoint=-1]` prints, per class group, how often the episode ends with Done (and
how often that Done succeeds) by the largest cosine similarity to the target among the objects in view when
Done is taken, then per target class its SR, how often it takes Done, how often the episode passes a pose from
which the target is in view (a success pose) and how often those episodes succeed, the mean steps taken in
view of it there, how often a random walk that never takes Done passes such a pose in the same episodes, the
mean actions taken, and how often the random walk passes one within the policy's own number of actions.
Writes nothing (the recipe study's questions: does the policy fail on unseen targets by stopping in the wrong
place, by never stopping, or by never coming where the target is?)."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from zson_jax import env as E
from zson_jax import evaluation as EV
from zson_jax import models
from zson_jax.actions import ACTIONS
from zson_jax.config import parse_overrides
from zson_jax.errors import UserError, cli
from zson_jax.learning import model_env
from zson_jax.run import load_run
from zson_jax.vocab import TARGETS

@dataclasses.dataclass
class EndsConfig:
    run_dir: str = ""
    scenes: str = "val"  # val or test
    episodes_per_room: int = 250
    checkpoint: int = -1  # -1: the latest


BINS = (-1.0, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.01)
DONE = ACTIONS.index("Done")


def random_walk_passes(bank, pose, target, max_steps, seed) -> np.ndarray:
    """Per episode: does a uniform random walk over the five moves and turns (never Done), from the episode's
    start to its step limit, pass a pose that sees the target? What exploring without a policy reaches."""
    next_pose, success = np.asarray(bank.next_pose), np.asarray(bank.success)
    rng, passed = np.random.default_rng(seed), np.zeros(len(pose), bool)
    for t in range(int(max_steps.max())):
        alive = t < max_steps
        passed |= alive & ((success[pose] >> target) & 1 == 1)
        pose = np.where(alive, next_pose[pose, rng.integers(0, DONE, len(pose))], pose)  # Done is the last action
    return passed


def analyse(run_dir: Path, scenes="val", per_room=250, checkpoint=-1) -> str:
    cfg, ex, _, step, runner = load_run(run_dir, checkpoint)
    if cfg.model != "ssnet":
        raise UserError(f"model={cfg.model}: this reads SSNet's observation (its cosine column)")
    eps = ex.episodes(per_room, cfg.eval_seed, scenes)
    s, n, tr = EV.evaluate(runner.params, cfg.model, ex.static.model_options, ex.env_cfg, ex.env_params, eps,
                           cfg.eval_seed, trace=True)
    last = np.clip(n - 1, 0, tr["action"].shape[0] - 1), np.arange(len(s))
    done = tr["action"][last] == DONE
    state = jax.vmap(E.start_state, in_axes=(None, 0, 0, 0, 0, 0))(
        ex.env_params, *(jnp.asarray(eps[k]) for k in ("scene", "slot", "pos", "rot", "max_steps")))
    ecfg = model_env(ex.env_cfg, models.get(cfg.model))
    obs = np.asarray(jax.vmap(ecfg.observation, in_axes=(None, None, 0, 0))(
        ecfg, ex.env_params, jnp.asarray(tr["pose"][last]), state.target))  # what the agent saw when it stopped
    cs = np.where(obs[..., 0] > 0, obs[..., 4], -1.0).max(1)
    target = np.asarray(state.target)
    # the poses at which each step's action was taken, while the episode ran: which of them see its target
    seeing = np.asarray(jax.vmap(E.target_visible, in_axes=(None, 0, None))(
        ex.env_params, jnp.asarray(tr["pose"]), state.target)) & (np.arange(len(tr["pose"]))[:, None] < n)
    passed, in_view = seeing.any(0), seeing.sum(0)
    walk = random_walk_passes(ex.env_params.bank, np.asarray(state.pose), target, eps["max_steps"], cfg.eval_seed)
    # the same walk cut at each episode's own length: a search too short, or one worse step for step than chance?
    walk_n = random_walk_passes(ex.env_params.bank, np.asarray(state.pose), target, np.asarray(n), cfg.eval_seed)
    out = [f"{run_dir} (checkpoint {step}), {scenes} scenes, {per_room} episodes per room type and group", "",
           "| group | largest cosine in view at Done | Done episodes | of all | success of these |", "|---|---|---|---|---|"]
    for g, group in enumerate(EV.GROUPS):
        m = eps["group"] == g
        for lo, hi in zip(BINS[:-1], BINS[1:]):
            k = m & done & (cs >= lo) & (cs < hi)
            if k.any():
                where = f"below {hi:.1f}, or nothing in view" if lo < 0 else f"[{lo:.1f}, {min(hi, 1):.1f}{']' if hi > 1 else ')'}"
                out.append(f"| {group} | {where} | {k.sum()} | {100 * k.sum() / m.sum():.1f}% | "
                           f"{100 * s[k].mean():.1f}% |")
        out.append(f"| {group} | no Done (the step limit) | {(m & ~done).sum()} | {100 * (m & ~done).sum() / m.sum():.1f}% | - |")
    out += ["", "| target | group | episodes | SR | ends with Done | passes a pose seeing it | SR of those | steps in "
            "view of it there | a random walk passes one | actions | a random walk of as many actions passes one |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for g, group in enumerate(EV.GROUPS):
        m = eps["group"] == g
        for t in [*np.unique(target[m]), None]:
            k = m & (target == t) if t is not None else m
            p = k & passed
            seen_there = (f"{100 * s[p].mean():.1f}% | {in_view[p].mean():.1f}" if p.any() else "- | -")
            out.append(f"| {TARGETS[t] if t is not None else 'all'} | {group} | {k.sum()} | {100 * s[k].mean():.1f}% | "
                       f"{100 * done[k].mean():.1f}% | {100 * p.mean() / k.mean():.1f}% | {seen_there} | "
                       f"{100 * walk[k].mean():.1f}% | {n[k].mean():.1f} | {100 * walk_n[k].mean():.1f}% |")
    return "\n".join(out)


@cli
def main(argv) -> int:
    cfg = parse_overrides(EndsConfig, argv)
    if not cfg.run_dir:
        raise UserError("pass run_dir=DIR [scenes=val|test] [episodes_per_room=N] [checkpoint=STEP]")
    if cfg.scenes not in ("val", "test"):
        raise UserError(f"scenes={cfg.scenes}: val or test")
    print(analyse(Path(cfg.run_dir), cfg.scenes, cfg.episodes_per_room, cfg.checkpoint))
    return 0


if __name__ == "__main__":
    sys.exit(main())
