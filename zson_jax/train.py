"""`python -m zson_jax.train key=value ...`: train a model (model=ssnet, zs_baseline, mjolnir) with synchronous
A2C, checkpoint, evaluate.

A run directory holds config.json, versions.json (packages, data hashes), metrics.jsonl (one line per
compiled call of `updates_per_call` updates; deterministic values only), timing.jsonl (wall-clock figures),
checkpoints/ (orbax, the last two kept), episodes.json, eval.json and eval_random.json.
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import time

from zson_jax.errors import UserError, cli, exit_on_sigint

EARLY_INTERRUPT = "interrupted before the first update (nothing to checkpoint); rerun with resume=true"
if __name__ == "__main__":  # `python -m zson_jax.train`: a Ctrl-C during the imports below exits cleanly too
    exit_on_sigint(EARLY_INTERRUPT)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from zson_jax import evaluation as EV  # noqa: E402
from zson_jax import learning as Lr  # noqa: E402
from zson_jax.config import TrainConfig, parse_overrides  # noqa: E402
from zson_jax.run import Checkpoints, Experiment, atomic_write, prepare_out_dir  # noqa: E402


def chunk_record(m: dict, host: dict) -> dict:
    """One metrics.jsonl line from a chunk's summed metrics (all values deterministic)."""
    u = float(m["updates"])
    ep = max(float(m["episodes"]), 1.0)
    return {"update": int(host["updates"]), "episodes": int(host["episodes"]), "env_steps": int(host["env_steps"]),
            "train_SR": round(100 * float(m["successes"]) / ep, 4), "train_SPL": round(100 * float(m["spl"]) / ep, 4),
            "train_ep_len": round(float(m["length"]) / ep, 4),
            "reward_per_step": round(float(m["reward"]) / float(m["steps"]), 6),
            **{k: round(float(m[k]) / u, 6) for k in ("loss", "policy_loss", "value_loss", "entropy", "grad_norm")}}


def run(cfg: TrainConfig) -> dict:
    from zson_jax import models

    if not models.get(cfg.model).trainable:
        raise UserError(f"model={cfg.model} has no parameters to train; evaluate it with "
                        f"`python -m zson_jax.evaluate model={cfg.model} split={cfg.split}`")
    out = prepare_out_dir(cfg)
    ex = Experiment(cfg)
    key = jax.random.PRNGKey(cfg.seed)
    init = jax.jit(ex.init)
    chunk = jax.jit(ex.chunk)
    runner = init(key, ex.hp, ex.env_params)
    host = {"updates": 0, "episodes": 0, "env_steps": 0}
    if cfg.devices != 1:  # data parallelism over a `data` mesh axis (see learning.shard_runner)
        runner = Lr.shard_runner(runner, Lr.data_mesh(cfg.devices or None))
    ckpt = Checkpoints(out / "checkpoints")
    metrics_path = out / "metrics.jsonl"
    if cfg.resume and ckpt.latest() is not None:
        step, runner, host = ckpt.restore(runner, host)
        if cfg.devices != 1:
            runner = Lr.shard_runner(runner, Lr.data_mesh(cfg.devices or None))
        lines = metrics_path.read_text().splitlines() if metrics_path.exists() else []
        kept = [ln for ln in lines if ln.strip() and json.loads(ln)["update"] <= host["updates"]]
        atomic_write(metrics_path, "".join(ln + "\n" for ln in kept))  # drop lines past the checkpoint
        print(f"resumed from checkpoint {step} ({host['episodes']} episodes)", file=sys.stderr)
    elif metrics_path.exists():
        metrics_path.unlink()
    episodes = ex.episodes()
    EV.save_episodes(out / "episodes.json", episodes)

    from tqdm import tqdm

    t0 = time.perf_counter()
    runner_c = chunk.lower(runner, ex.hp, ex.env_params).compile()
    compile_s = time.perf_counter() - t0
    bar = tqdm(total=cfg.total_episodes, initial=min(host["episodes"], cfg.total_episodes), unit="ep",
               dynamic_ncols=True, disable=None)
    next_eval = (host["episodes"] // cfg.eval_every + 1) * cfg.eval_every if cfg.eval_every else math.inf
    last_ckpt = host["updates"]
    interrupted = False

    def on_sigint(*_):
        nonlocal interrupted
        interrupted = True

    old_handler = signal.signal(signal.SIGINT, on_sigint)
    try:
        with open(metrics_path, "a") as mf, open(out / "timing.jsonl", "a") as tf:
            while host["episodes"] < cfg.total_episodes and not interrupted:
                t = time.perf_counter()
                new_runner, m = runner_c(runner, ex.hp, ex.env_params)
                m = jax.device_get(m)
                dt = time.perf_counter() - t
                if not all(np.isfinite(float(m[k])) for k in ("loss", "grad_norm")) or not all(
                        bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(new_runner.params)):
                    if ckpt.latest() is None:
                        ckpt.save(host["updates"], runner, host)
                    raise UserError(f"NaN or inf in training at update {host['updates'] + 1}..{host['updates'] + int(m['updates'])}"
                                    f"; stopped, the last good checkpoint ({ckpt.latest()}) is kept")
                runner = new_runner
                host = {"updates": host["updates"] + int(m["updates"]), "episodes": host["episodes"] + int(m["episodes"]),
                        "env_steps": host["env_steps"] + int(m["steps"])}
                rec = chunk_record(m, host)
                if host["episodes"] >= next_eval:
                    res = ex.evaluate(runner.params, episodes, seed=cfg.eval_seed)
                    rec["eval"] = {g: res[g]["L>=1"] if res[g] else None for g in EV.GROUPS}
                    next_eval += cfg.eval_every
                mf.write(json.dumps(rec) + "\n")
                mf.flush()
                tf.write(json.dumps({"update": host["updates"], "seconds": round(dt, 4),
                                     "env_sps": round(float(m["steps"]) / dt, 1)}) + "\n")
                tf.flush()
                if host["updates"] - last_ckpt >= cfg.checkpoint_every:
                    ckpt.save(host["updates"], runner, host)
                    last_ckpt = host["updates"]
                bar.update(min(host["episodes"], cfg.total_episodes) - bar.n)
                bar.set_postfix(sps=f"{float(m['steps']) / dt:,.0f}", SR=f"{rec['train_SR']:.1f}%",
                                len=f"{rec['train_ep_len']:.1f}", refresh=False)
        bar.close()
        if ckpt.latest() != host["updates"]:
            ckpt.save(host["updates"], runner, host)
    finally:
        signal.signal(signal.SIGINT, old_handler)
    if interrupted:
        print(f"interrupted: checkpoint {host['updates']} saved in {out}; rerun with resume=true to continue",
              file=sys.stderr)
        return {"interrupted": True}
    exit_on_sigint(f"interrupted during the final evaluation: checkpoint {host['updates']} is saved in {out}; "
                   f"rerun with resume=true to evaluate")
    print(f"compile {compile_s:.1f} s; evaluating on the 40 test scenes ...", file=sys.stderr)
    res = ex.evaluate(runner.params, episodes, seed=cfg.eval_seed)
    rnd = ex.evaluate({}, episodes, seed=cfg.eval_seed, model="random")
    atomic_write(out / "eval.json", json.dumps(res, indent=1))
    atomic_write(out / "eval_random.json", json.dumps(rnd, indent=1))
    print(EV.table({f"{ex.spec.label} (this run, {host['episodes']} episodes)": res, "Random (same evaluator)": rnd},
                   ex.split.name, paper=("Random", ex.spec.label)))
    return res


@cli
def main(argv) -> int:
    exit_on_sigint(EARLY_INTERRUPT)  # set-up and compilation; the training loop installs its own handler
    try:
        res = run(parse_overrides(TrainConfig, argv))
        return 130 if res.get("interrupted") else 0
    except KeyboardInterrupt:  # only if a library restored the default handler during set-up
        print(EARLY_INTERRUPT, file=sys.stderr)
        sys.stderr.flush()
        os._exit(130)  # skip interpreter teardown: XLA threads interrupted mid-compile can crash it


if __name__ == "__main__":
    sys.exit(main())
