"""How a trained run's evaluation episodes end: `python experiments/how_episodes_end.py run_dir=DIR [scenes=val]
[episodes_per_room=250] [checkpoint=-1]` prints, per class group, how often the episode ends with Done (and
how often that Done succeeds) by the largest cosine similarity to the target among the objects in view when
Done is taken, then per target class its SR and how often it takes Done. Writes nothing (the recipe study's
question: does the policy fail on unseen targets by stopping in the wrong place, or by never stopping?)."""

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
    out += ["", "| target | group | episodes | SR | ends with Done |", "|---|---|---|---|---|"]
    for g, group in enumerate(EV.GROUPS):
        m = eps["group"] == g
        for t in np.unique(target[m]):
            k = m & (target == t)
            out.append(f"| {TARGETS[t]} | {group} | {k.sum()} | {100 * s[k].mean():.1f}% | {100 * done[k].mean():.1f}% |")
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
