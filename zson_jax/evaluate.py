"""`python -m zson_jax.evaluate run_dir=DIR [scenes=test|val] [checkpoint=STEP] [episodes_per_room=N] [seed=S]
[actions=sampled|greedy]`:
evaluate a trained run on the 40 test scenes (or the validation scenes, to choose hyperparameters);
`python -m zson_jax.evaluate model=random split=SPLIT [out_dir=DIR]`: the same for a model without parameters,
no run directory needed.

A run's own evaluation (its latest checkpoint, its eval_episodes_per_room and eval_seed) writes eval.json and
episodes.json on the test scenes, eval_scenes=val.json and episodes_scenes=val.json on val, as training does;
any other setting writes files of its own, named after what differs (eval_checkpoint=400,seed=3.json and
episodes_checkpoint=400,seed=3.json), so that no evaluation overwrites another's result. A run that has not
reached its total_episodes (stopped, or still training) has no own evaluation yet: its latest checkpoint's
evaluation names the checkpoint too.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from zson_jax import evaluation as EV
from zson_jax import models
from zson_jax.config import TrainConfig, parse_overrides
from zson_jax.errors import UserError, cli
from zson_jax.run import Experiment, atomic_write, load_run


@dataclasses.dataclass
class EvalConfig:
    run_dir: str = ""  # a training run's directory
    model: str = ""  # without run_dir: a model without parameters (random)
    split: str = "14_8"  # without run_dir: the split whose classes are evaluated
    out_dir: str = ""  # without run_dir: where eval.json goes (default runs/eval_MODEL_SPLIT)
    checkpoint: int = -1  # a checkpoint step; -1: the latest
    episodes_per_room: int = 0  # 0: the run's eval_episodes_per_room (250 without a run)
    seed: int = -1  # fixes the episode list and the sampled actions; -1: the run's eval_seed (0 without a run)
    scenes: str = "test"  # test: the 40 test scenes; val: the validation scenes (vocab.VAL_SCENES)
    target: str = ""  # any AI2-THOR object type: zero-shot to it alone (one group named after it)
    keep_target_row: bool = False  # with target=: leave its detections in the input (an open-vocabulary detector)
    actions: str = "sampled"  # sampled from the policy (as released and in training's evaluations) or greedy (argmax)


def suffix(settings: dict, own: dict) -> str:
    """'' for a run's own evaluation (settings equal to `own`), else '_key=value,...' of those that differ."""
    text = lambda v: str(v).lower() if isinstance(v, bool) else str(v)  # noqa: E731  (as typed: true, not True)
    differ = [f"{k}={text(v)}" for k, v in settings.items() if v != own[k]]
    return "_" + ",".join(differ) if differ else ""


def own_settings(cfg: TrainConfig, steps, runner) -> dict:
    """The settings of the run's own evaluation (eval.json): the run's episode list and sampled actions at its
    latest checkpoint once it has finished; no checkpoint before (training's end will write that evaluation).
    `runner`: the restored one, the latest unless another checkpoint was asked for, which is named either way."""
    return {"checkpoint": max(steps) if int(runner.episodes) >= cfg.total_episodes else None,
            "episodes_per_room": cfg.eval_episodes_per_room, "seed": cfg.eval_seed, "actions": "sampled"}


def evaluate_untrained(ecfg: EvalConfig) -> int:
    spec = models.get(ecfg.model)
    if ecfg.actions != "sampled":
        raise UserError(f"actions={ecfg.actions} applies to a trained policy; model={ecfg.model} has none "
                        f"(its actions are drawn uniformly)")
    if spec.trainable:
        raise UserError(f"model={ecfg.model} is trained: pass run_dir=DIR of a run made with "
                        f"`python -m zson_jax.train model={ecfg.model} ...`")
    if ecfg.checkpoint >= 0:
        raise UserError(f"model={ecfg.model} has no checkpoints")
    per_room = ecfg.episodes_per_room or TrainConfig.eval_episodes_per_room
    seed = max(ecfg.seed, 0)
    ex = Experiment(TrainConfig(split=ecfg.split, model=ecfg.model))
    out = Path(ecfg.out_dir or f"runs/eval_{ecfg.model}_{ex.split.name}")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"out_dir {out} is not writable: {e.strerror}")
    episodes = ex.episodes(per_room, seed, ecfg.scenes)
    res = ex.evaluate({}, episodes, seed=seed)
    res.update(episodes_per_room=per_room, seed=seed, scenes=ecfg.scenes)
    tag = suffix({"scenes": ecfg.scenes, "episodes_per_room": per_room, "seed": seed},
                 {"scenes": "test", "episodes_per_room": TrainConfig.eval_episodes_per_room, "seed": 0})
    EV.save_episodes(out / f"episodes{tag}.json", episodes)
    atomic_write(out / f"eval{tag}.json", json.dumps(res, indent=1))
    print(EV.table({f"{spec.label} ({per_room} episodes per room and group)": res}, ex.split.name,
                   paper=(spec.label,)))
    print(f"wrote {out / f'eval{tag}.json'}", file=sys.stderr)
    return 0


def evaluate_target(ecfg: EvalConfig, cfg, ex, steps, step, runner, per_room: int, seed: int) -> int:
    """Zero-shot to one object type (any_target.py): eval_target=NAME[,...].json beside the run's own files."""
    from zson_jax import any_target as AT
    from zson_jax.ithor import read_package

    name = ecfg.target
    params, found = AT.target_params(ex, name, ecfg.keep_target_row, read_package(ex.info["package"]),
                                    ecfg.scenes)
    episodes = AT.episodes(ex.bank, found, np.asarray(params.bank.L)[:, AT.SLOT], per_room, seed)
    s, n = EV.evaluate(runner.params, cfg.model, ex.static.model_options, ex.env_cfg, params, episodes, seed,
                       actions=ecfg.actions)
    res = EV.metrics(episodes, s, n, ex.split, groups=(name,))
    trained = training_target(ex, name)
    res.update(model=cfg.model, target=name, keep_target_row=ecfg.keep_target_row, checkpoint=int(step),
               scenes=ecfg.scenes, found_in=[ex.info["scenes"][i] for i in np.flatnonzero(found)],
               actions=ecfg.actions, training_target=trained)
    settings = {"scenes": ecfg.scenes, "target": name, "keep_target_row": ecfg.keep_target_row, "checkpoint": step,
                "episodes_per_room": per_room, "seed": seed, "actions": ecfg.actions}
    tag = suffix(settings, {"scenes": "test", "target": None, "keep_target_row": False,
                            **own_settings(cfg, steps, runner)})
    run_dir = Path(ecfg.run_dir)
    EV.save_episodes(run_dir / f"episodes{tag}.json", episodes)
    atomic_write(run_dir / f"eval{tag}.json", json.dumps(res, indent=1))
    r1, r5 = res[name]["L>=1"], res[name]["L>=5"]
    cell = lambda r: f"{r['SR']:.1f} / {r['SPL']:.1f}" if r["SR"] is not None else "-"  # noqa: E731
    print(f"| model | {name} L>=1 SR / SPL | {name} L>=5 SR / SPL | episodes |\n|---|---|---|---|\n"
          f"| {ex.spec.label} (checkpoint {step}{', row kept' if ecfg.keep_target_row else ''}) | {cell(r1)} | "
          f"{cell(r5)} | {r1['episodes']} |")
    if trained:
        print(f"note: {name} was a possible training target of this run ({trained}): this is not zero-shot success",
              file=sys.stderr)
    print(f"wrote {run_dir / f'eval{tag}.json'}", file=sys.stderr)
    return 0


def training_target(ex, name: str) -> str:
    """Why `name` could be a target in this run's training episodes ('' where it could not): one of the split's seen
    classes, or, in a run with vocabulary-target episodes, a kept class those draw in some training scene."""
    from zson_jax.vocab import TARGETS, VOCAB_INDEX

    split = ex.split
    if name in TARGETS and name not in split.unseen:
        return "one of the split's seen classes"
    if ex.cfg.vocab_targets > 0 and name in VOCAB_INDEX and VOCAB_INDEX[name] in split.rows:
        row = list(split.rows).index(VOCAB_INDEX[name])
        ep = ex.env_params
        room_scenes, per_room = np.asarray(ep.room_scenes), np.asarray(ep.room_num_scenes)
        scenes = [s for r in range(len(per_room)) for s in room_scenes[r, :per_room[r]]]
        rows, count = np.asarray(ep.vocab_rows), np.asarray(ep.vocab_count)
        if any(row in rows[s, :count[s]] for s in scenes):
            return f"a vocabulary target of its vocab_targets={ex.cfg.vocab_targets} episodes"
    return ""


@cli
def main(argv) -> int:
    ecfg = parse_overrides(EvalConfig, argv)
    if ecfg.actions not in EV.ACTION_CHOICES:
        raise UserError(f"actions={ecfg.actions}: expected one of {', '.join(EV.ACTION_CHOICES)}")
    if not ecfg.run_dir:
        if not ecfg.model:
            raise UserError("pass run_dir=DIR (a training run), or model=random split=SPLIT")
        return evaluate_untrained(ecfg)
    cfg, ex, steps, step, runner = load_run(Path(ecfg.run_dir), ecfg.checkpoint)
    run_dir = Path(ecfg.run_dir)
    if ecfg.model and ecfg.model != cfg.model:
        raise UserError(f"model={ecfg.model} but {run_dir} holds a model={cfg.model} run (leave model= out)")
    per_room = ecfg.episodes_per_room or cfg.eval_episodes_per_room
    seed = cfg.eval_seed if ecfg.seed < 0 else ecfg.seed
    if ecfg.target:
        return evaluate_target(ecfg, cfg, ex, steps, step, runner, per_room, seed)
    if ecfg.keep_target_row:
        raise UserError("keep_target_row=true applies with target=CLASS")
    settings = {"checkpoint": step, "episodes_per_room": per_room, "seed": seed, "actions": ecfg.actions}
    own_run = own_settings(cfg, steps, runner)
    own = settings == own_run
    tag = suffix({"scenes": ecfg.scenes, **settings}, {"scenes": "test", **own_run})
    episodes = ex.episodes(per_room, seed, ecfg.scenes)
    EV.save_episodes(run_dir / f"episodes{tag}.json", episodes)
    res = ex.evaluate(runner.params, episodes, seed=seed, actions=ecfg.actions)
    if not own:  # the run's own evaluation is written as training writes it, so it reproduces its bytes
        res["checkpoint"] = int(step)
    atomic_write(run_dir / f"eval{tag}.json", json.dumps(res, indent=1))
    greedy = ", greedy" if ecfg.actions == "greedy" else ""
    print(EV.table({f"{ex.spec.label} (checkpoint {step}, {ecfg.scenes} scenes{greedy})": res}, ex.split.name,
                   paper=("Random", ex.spec.label)))
    print(f"wrote {run_dir / f'eval{tag}.json'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
