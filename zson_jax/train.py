"""`python -m zson_jax.train key=value ...`: train SSNet with synchronous A2C, checkpoint, evaluate.

A run directory holds config.json, versions.json (packages, data hashes), metrics.jsonl (one line per
compiled call of `updates_per_call` updates; deterministic values only), timing.jsonl (wall-clock figures),
checkpoints/ (orbax, the last two kept), episodes.json, eval.json and eval_random.json.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import signal
import sys
import time
from importlib import metadata
from pathlib import Path

from zson_jax.errors import UserError, cli, exit_on_sigint

EARLY_INTERRUPT = "interrupted before the first update (nothing to checkpoint); rerun with resume=true"
if __name__ == "__main__":  # `python -m zson_jax.train`: a Ctrl-C during the imports below exits cleanly too
    exit_on_sigint(EARLY_INTERRUPT)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from zson_jax import env as E  # noqa: E402
from zson_jax import evaluate as EV  # noqa: E402
from zson_jax import learning as Lr  # noqa: E402
from zson_jax.config import RUN_INDEPENDENT, TrainConfig, from_saved, parse_overrides, to_dict  # noqa: E402
from zson_jax.ithor import package_path  # noqa: E402
from zson_jax.scenes import load_bank  # noqa: E402
from zson_jax.vocab import parse_split  # noqa: E402


class Experiment:
    """What a config builds: the split, the bank's device arrays, the static config and the train functions."""

    def __init__(self, cfg: TrainConfig, bank_info=None):
        self.cfg = cfg
        self.split = parse_split(cfg.split)
        self.bank, self.info = bank_info or load_bank()
        # A sharded run builds observations with XLA: GSPMD cannot split the kernel's batch and would gather it.
        observe = "xla" if cfg.observe == "auto" and cfg.devices != 1 else cfg.observe
        self.env_cfg = E.EnvConfig(num_rows=len(self.split.rows), partial_reward=cfg.partial_reward, observe=observe)
        self.env_params = E.make_params(self.bank, self.split, cfg.partial_reward_scale, cfg.glove or None)
        self.static = Lr.StaticConfig(env=self.env_cfg, num_envs=cfg.num_envs, rollout_steps=cfg.rollout_steps,
                                      self_attention=cfg.self_attention, max_grad_norm=cfg.max_grad_norm,
                                      updates_per_call=cfg.updates_per_call, matmul_dtype=cfg.matmul_dtype)
        self.hp = Lr.HParams.make(cfg.lr, cfg.entropy_coef, cfg.value_coef, cfg.gamma, cfg.gae_tau,
                                  cfg.partial_reward_scale)
        self.init, self.update, self.chunk, self.train, self.model = Lr.make_train(self.static)

    def episodes(self, per_room=None, seed=None):
        return EV.make_episodes(self.bank, self.split, per_room or self.cfg.eval_episodes_per_room,
                                self.cfg.eval_seed if seed is None else seed)

    def evaluate(self, params, episodes, seed=0, random_policy=False):
        s, n = EV.evaluate(params, self.cfg.self_attention, self.env_cfg, self.env_params, episodes, seed,
                           random_policy, self.cfg.matmul_dtype)
        res = EV.metrics(episodes, s, n, self.split)
        res["model"] = "random" if random_policy else self.cfg.model
        return res


def versions() -> dict:
    pk = ("jax", "jaxlib", "flax", "optax", "chex", "numpy", "orbax-checkpoint", "omegaconf")
    data = package_path().parent
    return {"python": platform.python_version(), "platform": platform.platform(),
            "packages": {p: metadata.version(p) for p in pk},
            "data_sha256": {f.name: hashlib.sha256(f.read_bytes()).hexdigest()
                            for f in sorted(data.iterdir()) if f.suffix in (".gz", ".txt")}}


def atomic_write(path: Path, text: str):
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


class Checkpoints:
    """Orbax checkpoints of the whole runner state plus the host counters; writes are atomic (orbax
    finalises a step directory only when complete), so a kill mid-write leaves the previous one usable."""

    def __init__(self, directory: Path):
        import orbax.checkpoint as ocp

        self.ocp = ocp
        self.mngr = ocp.CheckpointManager(directory.resolve(), options=ocp.CheckpointManagerOptions(
            max_to_keep=2, create=True, enable_async_checkpointing=False))

    def latest(self):
        return self.mngr.latest_step()

    def save(self, step: int, runner, host: dict):
        from flax import serialization

        tree = {"runner": serialization.to_state_dict(runner), "host": {k: np.asarray(v) for k, v in host.items()}}
        self.mngr.save(step, args=self.ocp.args.StandardSave(tree))
        self.mngr.wait_until_finished()

    def restore(self, template_runner, host_template: dict, step: int | None = None):
        from flax import serialization

        step = self.latest() if step is None else step
        target = {"runner": serialization.to_state_dict(template_runner),
                  "host": {k: np.asarray(v) for k, v in host_template.items()}}
        abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype), target)
        try:
            tree = self.mngr.restore(step, args=self.ocp.args.StandardRestore(abstract))
        except Exception as e:  # orbax raises several types for mismatched or damaged trees
            raise UserError(f"checkpoint {step} cannot be restored into this config ({type(e).__name__}: "
                            f"{str(e).splitlines()[0][:160]})")
        runner = serialization.from_state_dict(template_runner, tree["runner"])
        return step, runner, {k: v.item() for k, v in tree["host"].items()}


def prepare_out_dir(cfg: TrainConfig) -> Path:
    out = Path(cfg.out_dir)
    conf = out / "config.json"
    updated = None
    if conf.exists():
        if not cfg.resume:
            raise UserError(f"out_dir {out} already holds a run (config.json); pass resume=true to continue it or "
                            f"choose another out_dir")
        try:
            old = from_saved(json.loads(conf.read_text()))
        except json.JSONDecodeError:
            raise UserError(f"{conf} is not valid JSON: cannot resume from it")
        new = to_dict(cfg)
        diff = sorted(k for k in new if k not in RUN_INDEPENDENT and old.get(k) != new[k])
        if diff:
            changes = ", ".join(f"{k}: {old.get(k)!r} -> {new[k]!r}" for k in diff)
            raise UserError(f"checkpoint in {out} is from a different config ({changes})")
        # The run-independent keys as this resume sets them (a raised total_episodes says how long the run
        # now is), so that config.json keeps describing the run; resume itself stays as first recorded.
        new["resume"] = old.get("resume", False)
        updated = new if new != old else None
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write_test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise UserError(f"out_dir {out} is not writable: {e.strerror}")
    if updated is not None:  # only set when resuming an existing run
        atomic_write(conf, json.dumps(updated, indent=1))
    if not conf.exists():
        atomic_write(conf, json.dumps(to_dict(cfg), indent=1))
        atomic_write(out / "versions.json", json.dumps(versions(), indent=1))
    return out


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
    rnd = ex.evaluate(runner.params, episodes, seed=cfg.eval_seed, random_policy=True)
    atomic_write(out / "eval.json", json.dumps(res, indent=1))
    atomic_write(out / "eval_random.json", json.dumps(rnd, indent=1))
    print(EV.table({f"SSNet (this run, {host['episodes']} episodes)": res, "Random (same evaluator)": rnd},
                   ex.split.name))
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
