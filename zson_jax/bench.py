"""`python -m zson_jax.bench [key=value ...]`: throughput on the real scene bank, one JSON line.

env_sps: random actions through `env.step` (the model's observations built, auto-reset) over num_envs
environments. Both rates run the default recipe's traced settings (TrainConfig's, as `train` gives them).
train_sps: the full A2C update loop with the paper-size model (`model=`, SSNet by default: rollout, loss,
gradient, optimizer).
flops_per_step: counted from the layer sizes (the spec's `flops`), 3 + 2 / rollout_steps forwards per step.
mfu: against the float32 matrix product measured in the same run (the issue's definition); mfu_bf16 against
the bfloat16 one (float32 accumulation), the roof of the AMX units that matmul_dtype=bfloat16 uses.
eval_episodes_per_s: the evaluator (sampled actions, up to 100 / 200 steps) on the test episode list of
`eval_episodes_per_room` per room type and group, with the freshly initialised policy; its loop ends with the
list's longest episode, eval_steps steps (a trained policy's lists mostly run to the 200-step cap, so they are
slower per episode). Compilation and a warm-up call are timed apart from the rates.
"""

from __future__ import annotations

import dataclasses
import json
import resource
import sys
import time

import jax
import jax.numpy as jnp

from zson_jax import env as E
from zson_jax import evaluation as EV
from zson_jax import learning as Lr
from zson_jax import models
from zson_jax.actions import NUM_ACTIONS
from zson_jax.config import TrainConfig, neutral_where_unused, parse_overrides
from zson_jax.errors import UserError, cli
from zson_jax.run import Experiment
from zson_jax.timing import best_time, cpu_info, matmul_gflops, timed


@dataclasses.dataclass
class BenchConfig:
    split: str = "14_8"
    model: str = "ssnet"  # the model whose training step is timed
    num_envs: int = 256
    rollout_steps: int = 20
    updates_per_call: int = 10  # updates per timed call
    env_steps_per_call: int = 200  # environment steps per timed call of env_sps
    repeats: int = 3  # timed calls after the warm-up; the fastest counts
    matmul_size: int = 2048  # of the square products that give the machine's GFLOP/s (mfu's denominator)
    matmul_dtype: str = TrainConfig.matmul_dtype  # as training uses by default
    observe: str = TrainConfig.observe
    attention: str = TrainConfig.attention
    attention_kernel_from: int = TrainConfig.attention_kernel_from
    weight_grad: str = TrainConfig.weight_grad
    lstm_product: str = TrainConfig.lstm_product
    eval_episodes_per_room: int = 250  # the test list whose evaluation is timed (2,000 episodes for 14_8)


def make_env_loop(ecfg: E.EnvConfig, num_envs: int, num_steps: int):
    """(key, env_params) -> a scalar: `num_steps` steps of random actions over `num_envs` environments, what
    env_sps measures. The observation is carried, so that every step writes it whole (as a rollout does),
    and read once at the end. The randomness (a random action and the auto-reset words of every environment)
    is hashed from per-step seeds drawn before the loop in one threefry call (`env.hash_words`): XLA:CPU
    runs threefry as a loop of small kernels, three of which per step cost 5% of the loop's time at 256
    environments (docs/performance.md)."""

    def env_loop(key, ep):
        k_reset, k_steps = jax.random.split(key)
        state, obs = jax.vmap(E.reset, in_axes=(None, None, 0))(ecfg, ep, jax.random.split(k_reset, num_envs))
        seeds = jax.random.bits(k_steps, (num_steps, 2, 2), jnp.uint32)

        def body(c, seed):
            state, obs, acc = c
            action = E.uniform_index(E.hash_words(seed[0], (num_envs,)), NUM_ACTIONS)
            state, obs, reward, _, _ = jax.vmap(E.step, in_axes=(None, None, 0, 0, 0))(
                ecfg, ep, state, action, E.hash_words(seed[1], (num_envs, E.RESET_WORDS)))
            return (state, obs, acc + reward.sum()), None

        (_, obs, acc), _ = jax.lax.scan(body, (state, obs, jnp.zeros(())), seeds)
        return acc + sum(jnp.sum(x) for x in jax.tree.leaves(obs))

    return env_loop


@cli
def main(argv) -> int:
    cfg = parse_overrides(BenchConfig, argv)
    tc = TrainConfig(split=cfg.split, model=cfg.model, num_envs=cfg.num_envs, rollout_steps=cfg.rollout_steps,
                     updates_per_call=cfg.updates_per_call, matmul_dtype=cfg.matmul_dtype, observe=cfg.observe,
                     attention=cfg.attention, attention_kernel_from=cfg.attention_kernel_from,
                     weight_grad=cfg.weight_grad, lstm_product=cfg.lstm_product)
    neutral_where_unused(tc, set())  # another model takes SSNet's shares at 0, as train gives it
    if not models.get(tc.model).trainable:
        raise UserError(f"model={cfg.model} has no training step to measure")
    ex = Experiment(tc)
    ep, N = ex.env_params, cfg.num_envs
    ecfg = Lr.model_env(ex.env_cfg, ex.spec)

    hp = ex.hp  # the default recipe's traced settings (its shares of hidden and vocabulary episodes), as train runs
    env_loop = make_env_loop(ecfg, N, cfg.env_steps_per_call)
    _, env_compile, env_dt = timed(env_loop, jax.random.PRNGKey(0), hp.on(ep), repeats=cfg.repeats)
    runner = jax.jit(ex.init)(jax.random.PRNGKey(0), hp, ep)
    compiled, train_compile, train_dt = timed(ex.chunk, runner, hp, ep, repeats=cfg.repeats)
    steps = N * cfg.rollout_steps * cfg.updates_per_call
    # Counted, not from XLA's cost analysis (which counts a scan body once, not once per iteration): per env
    # step the rollout's forward and its backward (2x), and per rollout two forwards more for every env
    # (V of the last state, V of the state a truncated episode ended in).
    flops_per_step = (3 + 2 / cfg.rollout_steps) * ex.spec.flops(ex.static.model_options)
    # The evaluator as training and `evaluate` use it (compiled once per model and shape), on the test list.
    episodes = {k: jnp.asarray(v) for k, v in ex.episodes(cfg.eval_episodes_per_room, 0).items()}
    evaluator = EV.make_evaluator(cfg.model, ex.static.model_options, ex.env_cfg)
    t0 = time.perf_counter()
    eval_compiled = evaluator.lower(runner.params, ep, episodes, jax.random.key(0)).compile()
    eval_compile = time.perf_counter() - t0
    eval_dt, (_, lengths, *_) = best_time(eval_compiled, runner.params, ep, episodes, jax.random.key(0),
                                          repeats=cfg.repeats, with_output=True)
    eval_steps = int(jnp.max(lengths))
    gf = matmul_gflops(cfg.matmul_size, cfg.repeats)
    gf16 = matmul_gflops(cfg.matmul_size, cfg.repeats, jnp.bfloat16)
    train_sps = steps / train_dt
    out = {"device": jax.devices()[0].device_kind, "cpu": cpu_info()["model"], "model": cfg.model, "num_envs": N, "rollout_steps": cfg.rollout_steps,
           "matmul_dtype": cfg.matmul_dtype, "observe": ("kernel" if E.use_kernel(ecfg) else "xla") if ecfg.observation is E.rows_observation else "-",
           "attention": ex.static.attention if ex.spec.name == "ssnet" and tc.self_attention else "-",
           "weight_grad": cfg.weight_grad, "lstm_product": ex.static.lstm_product,
           "env_sps": round(N * cfg.env_steps_per_call / env_dt), "train_sps": round(train_sps),
           "compile_s": round(env_compile + train_compile, 2), "env_compile_s": round(env_compile, 2),
           "train_compile_s": round(train_compile, 2),
           "eval_episodes": int(episodes["scene"].shape[0]),
           "eval_episodes_per_s": round(int(episodes["scene"].shape[0]) / eval_dt, 1),
           "eval_steps": eval_steps, "eval_compile_s": round(eval_compile, 2),
           "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
           "flops_per_step": round(flops_per_step), "matmul_gflops": round(gf, 1),
           "matmul_bf16_gflops": round(gf16, 1),
           "mfu": round(train_sps * flops_per_step / (gf * 1e9), 4),
           "mfu_bf16": round(train_sps * flops_per_step / (gf16 * 1e9), 4)}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
