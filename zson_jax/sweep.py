"""`python -m zson_jax.sweep out_dir=DIR seed=0,1,2 lr=1e-4,3e-4 [any train key=value or key=v1,v2,...]`.

Every key of `python -m zson_jax.train` takes a comma list; the sweep is the cross product of the lists, one
run directory per member, `DIR/<key=value,...>/` (the keys given more than one value), holding the files of a
single run, and `DIR/sweep.json` listing them. Members that differ only in traced settings (seed and the
hyperparameters of `learning.HParams`) are vmapped in one compiled program; members that differ in anything
else (num_envs, rollout_steps, model, split, self_attention, matmul_dtype, total_episodes, ...)
form separate programs, run one after another. A split that is itself a list of classes is written with `;`
between the members' splits when there are several: `split="Toaster,Laptop;Pillow,CD"`.

Before anything is written the sweep prints its members, its programs and an estimate of the wall time and of
the memory, and refuses a sweep that would not fit in memory. `resume=true` continues a killed sweep exactly
and extends a finished one whose total_episodes was raised.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import sys
from pathlib import Path

from zson_jax.errors import EARLY_INTERRUPT, UserError, cli, exit_on_sigint

if __name__ == "__main__":
    exit_on_sigint(EARLY_INTERRUPT)

from zson_jax import evaluation as EV  # noqa: E402
from zson_jax.config import TrainConfig, key_values, parse_overrides, stop_loss_on, to_dict  # noqa: E402
from zson_jax.vocab import SPLITS  # noqa: E402

TRACED = ("seed", "lr", "entropy_coef", "value_coef", "gamma", "gae_tau", "partial_reward_scale", "partial_reward",
          "hide_target", "lr_final_scale", "lr_decay_episodes", "entropy_floor", "entropy_floor_coef", "shuffle_rows",
          "hidden_partial_reward", "failed_done_reward", "vocab_targets", "stop_loss_coef",
          "stop_out_of_view_weight", "stop_loss_decay_episodes", "adam_eps")
SINGLE = ("out_dir", "resume")  # keys of the sweep itself: one value
NOT_PROGRAM = set(TRACED) | set(SINGLE) | {"preset"}  # keys that do not separate programs
ASSUMED_EPISODE_STEPS = 20  # for the wall-time estimate: training episodes run 6-25 steps in the records
ASSUMED_UTILISATION = 0.5  # of the float32 matrix-product rate, for the estimate (docs/performance.md)


@dataclasses.dataclass
class Member:
    name: str
    settings: dict  # the swept keys' values, as given
    cfg: TrainConfig


def split_values(key: str, text: str) -> list[str]:
    if key == "split" and ";" in text:
        items = text.split(";")
    elif key == "split" and not all(v in SPLITS for v in text.split(",")):
        items = [text]  # one custom split: a comma list of classes
    else:
        items = text.split(",")
    if any(not v.strip() for v in items):
        raise UserError(f"{key}={text!r}: an empty value in the list")
    seen = set()
    for v in items:
        if v in seen:
            raise UserError(f"{key}={text!r}: the value {v!r} is repeated")
        seen.add(v)
    return items


def parse(argv: list[str]) -> tuple[dict, list[Member]]:
    """`key=value|v1,v2` arguments -> (the sweep's own settings, its members), every member validated as a
    train config; UserError (nothing written) on any mistake."""
    lists: dict[str, list[str]] = {}
    own = {"out_dir": "runs/sweep", "resume": "false"}
    given = set()
    for k, v in key_values(TrainConfig, argv):
        if k in given:
            raise UserError(f"key {k!r} is given twice (give one comma list)")
        given.add(k)
        if k in SINGLE:
            if "," in v:
                raise UserError(f"{k}={v!r}: {k} takes one value, not a list")
            own[k] = v
            continue
        lists[k] = split_values(k, v)
    swept = [k for k, vs in lists.items() if len(vs) > 1]
    if not swept:
        raise UserError("nothing to sweep: give some key a comma list (a single run is `python -m zson_jax.train`)")
    if "devices" in lists and lists["devices"] != ["1"]:
        raise UserError("devices: a sweep runs on one device (vmapped members); devices applies to single runs")
    parse_overrides(TrainConfig, [f"resume={own['resume']}"])  # a bad resume value, said as train says it
    members, names = [], {}
    out = Path(own["out_dir"])
    for combo in itertools.product(*lists.values()):
        values = dict(zip(lists, combo))
        settings = {k: values[k] for k in swept}
        name = ",".join(f"{k}={v}" for k, v in settings.items()).replace(os.sep, "_")
        cfg = parse_overrides(TrainConfig, [f"{k}={v}" for k, v in values.items()]
                              + [f"out_dir={out / name}", f"resume={own['resume']}"])
        key = json.dumps({k: v for k, v in to_dict(cfg).items() if k not in ("out_dir", "preset")}, sort_keys=True)
        if key in names:
            raise UserError(f"members {names[key]} and {name} are the same run (equal values written differently)")
        names[key] = name
        members.append(Member(name, settings, cfg))
    from zson_jax import models

    for mb in members:
        if not models.get(mb.cfg.model).trainable:
            raise UserError(f"model={mb.cfg.model} has no parameters to train; evaluate it with "
                            f"`python -m zson_jax.evaluate model={mb.cfg.model}`")
    own["resume"] = members[0].cfg.resume
    return own, members


def programs(members: list[Member]) -> list[list[Member]]:
    """Members grouped by everything but the traced settings (and whether the stop loss is on: a static switch of
    the program), in the order they first appear."""
    groups: dict[str, list[Member]] = {}
    for mb in members:
        key = json.dumps({**{k: v for k, v in to_dict(mb.cfg).items() if k not in NOT_PROGRAM},
                          "stop_loss": stop_loss_on(mb.cfg)}, sort_keys=True)
        groups.setdefault(key, []).append(mb)
    return list(groups.values())


def describe(group: list[Member]) -> str:
    c = group[0].cfg
    fixed = f"model={c.model} split={c.split} num_envs={c.num_envs} rollout_steps={c.rollout_steps}"
    if c.model == "ssnet":
        fixed += f" self_attention={str(c.self_attention).lower()}"
    fixed += f" matmul_dtype={c.matmul_dtype}"
    if c.detect_distance != TrainConfig.detect_distance:  # another bank: worth naming
        fixed += f" detect_distance={c.detect_distance:g}"
    return f"{fixed}, {len(group)} member(s) vmapped: " + "; ".join(mb.name for mb in group)


def estimate_seconds(prog, group: list[Member], gflops: float) -> float:
    """A rough wall time: the members' env steps (ASSUMED_EPISODE_STEPS per episode) times the counted FLOPs
    per step, at ASSUMED_UTILISATION of the measured float32 product rate."""
    spec, opts = prog.ex.spec, prog.ex.static.model_options
    per_step = (3 + 2 / group[0].cfg.rollout_steps) * spec.flops(opts)
    steps = sum(mb.cfg.total_episodes for mb in group) * ASSUMED_EPISODE_STEPS
    return steps * per_step / (ASSUMED_UTILISATION * gflops * 1e9)


def check_resume(out: Path, members: list[Member], resume: bool):
    listing = out / "sweep.json"
    if not listing.exists():
        return
    if not resume:
        raise UserError(f"out_dir {out} already holds a sweep (sweep.json); pass resume=true to continue it or "
                        f"choose another out_dir")
    try:
        old = {m["name"] for m in json.loads(listing.read_text())["members"]}
    except (json.JSONDecodeError, KeyError, TypeError):
        raise UserError(f"{listing} is not a zson_jax sweep listing: cannot resume from it")
    new = {mb.name for mb in members}
    if old != new:
        added, missing = sorted(new - old), sorted(old - new)
        raise UserError(f"resume=true with other members than {listing} lists (added: {', '.join(added) or '-'}; "
                        f"missing: {', '.join(missing) or '-'}); sweep into a new out_dir")


def run(argv: list[str]) -> int:
    from zson_jax.loop import check_memory, compile_program, progress_bar, train
    from zson_jax.run import Experiment, atomic_write, check_out_dir, check_writable, hold_out_dir, prepare_out_dir
    from zson_jax.scenes import load_bank
    from zson_jax.timing import matmul_gflops

    own, members = parse(argv)
    out = Path(own["out_dir"])
    check_resume(out, members, own["resume"])
    check_writable(out)
    resumed = [check_out_dir(mb.cfg) for mb in members]
    groups = programs(members)
    print(f"sweep of {len(members)} members into {out}, {len(groups)} program(s), one after another:")
    banks = {b: load_bank(b[0] or None, detect_distance=b[1])
             for b in sorted({(mb.cfg.bank, mb.cfg.detect_distance) for mb in members})}
    gflops = matmul_gflops(1024, 2)
    progs, need, secs = [], 0, 0.0
    for g, group in enumerate(groups):
        # programs of one split share its device arrays
        ex = Experiment(group[0].cfg, banks[group[0].cfg.bank, group[0].cfg.detect_distance],
                        vocab_episodes=any(mb.cfg.vocab_targets > 0 for mb in group))
        what = f"program {g + 1} ({describe(group)})"
        prog = compile_program([mb.cfg for mb in group], vmapped=True, ex=ex, what=what)
        est = estimate_seconds(prog, group, gflops)
        print(f"  program {g + 1}: {describe(group)}\n    memory of its training call {prog.memory_bytes / 2**30:.2f} "
              f"GiB, about {est / 60:.0f} min (rough: {ASSUMED_EPISODE_STEPS} steps per episode, counted FLOPs)",
              flush=True)
        check_memory(prog.memory_bytes, what)
        progs.append(prog)
        need, secs = max(need, prog.memory_bytes), secs + est
    print(f"  estimated: about {secs / 60:.0f} min in all, peak memory about {need / 2**30:.2f} GiB for training "
          f"(the scene bank included)", flush=True)
    hold_out_dir(out)  # its sweep.json (created if need be); each member's directory is held by prepare_out_dir
    for mb, res in zip(members, resumed):
        prepare_out_dir(mb.cfg, res)
    listing = {"command": "python -m zson_jax.sweep " + " ".join(argv),
               "members": [{"name": mb.name, "dir": mb.name, "settings": mb.settings,
                            "program": next(g for g, grp in enumerate(groups) if mb in grp)} for mb in members],
               "programs": [{"members": [mb.name for mb in grp], "describe": describe(grp),
                             "memory_bytes": p.memory_bytes} for grp, p in zip(groups, progs)]}
    atomic_write(out / "sweep.json", json.dumps(listing, indent=1))

    bar = progress_bar(sum(mb.cfg.total_episodes for mb in members))
    rows, failed = {}, []
    for group, prog in zip(groups, progs):
        res = train(prog, [Path(mb.cfg.out_dir) for mb in group], bar=bar)
        if res["interrupted"]:
            bar.close()
            print(f"interrupted: checkpoints saved under {out}; rerun the same command with resume=true to continue",
                  file=sys.stderr)
            return 130
        for mb, state, r in zip(group, res["members"], res["results"]):
            if r is None:
                failed.append(f"{mb.name} ({state.failed})")
            else:
                rows[mb.name] = r
        rows.setdefault(f"Random ({group[0].cfg.split}, same evaluator)", res["random"])
    bar.close()
    print(EV.table(rows, members[0].cfg.split if len({mb.cfg.split for mb in members}) == 1 else "", paper=()))
    if failed:
        raise UserError(f"{len(failed)} member(s) stopped with NaN or inf: " + "; ".join(failed))
    return 0


@cli
def main(argv) -> int:
    exit_on_sigint(EARLY_INTERRUPT)
    try:
        return run(argv)
    finally:
        if "zson_jax.run" in sys.modules:  # loaded by run(); a --help or a refused key never imports it
            sys.modules["zson_jax.run"].release_out_dirs()


if __name__ == "__main__":
    sys.exit(main())
