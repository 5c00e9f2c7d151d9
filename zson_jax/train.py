"""`python -m zson_jax.train key=value ...`: train a model (model=ssnet, zs_baseline, mjolnir) with synchronous
A2C, checkpoint, evaluate.

A run directory holds config.json, versions.json (packages, data hashes), metrics.jsonl (one line per
compiled call of `updates_per_call` updates; deterministic values only), timing.jsonl (wall-clock figures),
checkpoints/ (orbax, the last two kept), episodes.json, eval.json and eval_random.json.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from zson_jax import distributed as D  # no jax: a supervising process never imports it
from zson_jax.errors import EARLY_INTERRUPT, UserError, cli, exit_on_sigint

if __name__ == "__main__":  # `python -m zson_jax.train`: a Ctrl-C during the imports below exits cleanly too
    exit_on_sigint(EARLY_INTERRUPT)
    # A process of a group supervises its worker before the heavy imports (one interpreter with jax per process).
    if (_supervised := cli(lambda argv: D.supervise("zson_jax.train", argv))()) is not None:
        sys.exit(_supervised)

from zson_jax import evaluation as EV  # noqa: E402
from zson_jax.config import TrainConfig, parse_overrides, to_dict  # noqa: E402
from zson_jax.loop import check_memory, compile_program, train  # noqa: E402
from zson_jax.run import check_out_dir, check_writable, hold_out_dir, prepare_out_dir, release_out_dirs  # noqa: E402


def run(cfg: TrainConfig) -> dict:
    from zson_jax import models

    if not models.get(cfg.model).trainable:
        raise UserError(f"model={cfg.model} has no parameters to train; evaluate it with "
                        f"`python -m zson_jax.evaluate model={cfg.model} split={cfg.split}`")
    resumed = check_out_dir(cfg)  # a guarded or unwritable out_dir fails before the compile
    if D.is_main():
        check_writable(Path(cfg.out_dir))
        if resumed is not None:  # a run another process is continuing fails before the compile too
            hold_out_dir(Path(cfg.out_dir))
    what = f"num_envs={cfg.num_envs} rollout_steps={cfg.rollout_steps} model={cfg.model}"
    prog = compile_program([cfg], vmapped=False, what=what)
    check_memory(prog.memory_bytes, what)
    if D.process_count() > 1:  # process 0 writes the run directory; the others join once it exists
        out = prepare_out_dir(cfg, resumed) if D.is_main() else Path(cfg.out_dir)
        D.barrier("out_dir")
    else:
        out = prepare_out_dir(cfg, resumed)
    res = train(prog, [out])
    mb = res["members"][0]
    if res["interrupted"]:
        print(f"interrupted: checkpoint {mb.host['updates']} saved in {out}; rerun with resume=true to continue",
              file=sys.stderr)
        return {"interrupted": True}
    spec = prog.ex.spec
    if not D.is_main():
        return {}
    print(EV.table({f"{spec.label} (this run, {mb.host['episodes']} episodes)": res["results"][0],
                    "Random (same evaluator)": res["random"]}, prog.ex.split.name, paper=("Random", spec.label)))
    return res["results"][0]


@cli
def main(argv) -> int:
    supervised = D.supervise("zson_jax.train", argv)  # a process of a group: run it in a watched child
    if supervised is not None:
        return supervised
    exit_on_sigint(EARLY_INTERRUPT)  # set-up and compilation; the training loop installs its own handler
    try:
        multi = D.initialize(argv)  # before anything starts JAX's backends
        cfg = parse_overrides(TrainConfig, argv)
        if multi:
            D.check_same(to_dict(cfg))
        try:
            res = run(cfg)
        finally:
            release_out_dirs()
        return 130 if res.get("interrupted") else 0
    except KeyboardInterrupt:  # only if a library restored the default handler during set-up
        print(EARLY_INTERRUPT, file=sys.stderr)
        sys.stderr.flush()
        os._exit(130)  # skip interpreter teardown: XLA threads interrupted mid-compile can crash it


if __name__ == "__main__":
    sys.exit(main())
