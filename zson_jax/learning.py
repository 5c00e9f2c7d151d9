"""Synchronous A2C for any registered model (models/), PureJaxRL style: `make_train(static)` gives pure
functions of a PRNG key and traced hyperparameters; one update = a T-step rollout of N vmapped environments,
GAE, the loss and its gradient, the optimizer; `chunk` scans many updates per host call and reduces their
metrics in the scan. A model with dropout (ZS-Baseline) drops in the differentiated rollout; the bootstrap
values V(s_T) are taken without it.

Loss (SAVN / SSNet A3C, on batch means): policy -log pi(a) * A, value value_coef * 0.5 (R - V)^2,
minus entropy_coef * entropy (raised by entropy_floor_coef while the batch's entropy is under entropy_floor), plus
stop_loss_coef times the cross-entropy of Done's probability against whether the target is in view (beyond the paper;
the weight falls linearly to 0 over stop_loss_decay_episodes where that is set).
A is GAE(gamma, tau); it bootstraps from V(s_T) where an episode was cut by
the step limit (truncation) or by the end of the rollout, and from 0 where it ended with Done.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from zson_jax import env as E
from zson_jax import models
from zson_jax.actions import DONE, NUM_ACTIONS
from zson_jax.models.layers import from_bits, unpack_bf16

METRIC_KEYS = ("episodes", "successes", "spl", "length", "steps", "reward", "loss", "policy_loss", "value_loss",
               "entropy", "grad_norm", "updates")


@dataclasses.dataclass(frozen=True)
class StaticConfig:
    """Everything that fixes shapes or code paths (a change recompiles)."""

    env: E.EnvConfig
    model: str = "ssnet"  # a name of the models registry
    num_envs: int = 256
    rollout_steps: int = 20
    self_attention: bool = True
    matmul_dtype: str = "float32"  # the library default is the exact one; the command line's auto picks by machine
    attention: str = "xla"  # SSNet's self-attention: "xla" or the CPU "kernel" (models.layers.attend_kernel)
    max_grad_norm: float = 100.0
    updates_per_call: int = 10
    # how the LSTM kernel's gradient is formed (WEIGHT_GRADS): "hoisted", one product over the rollout after the
    # backward scan (faster), or "per_step", autodiff's T products accumulated inside it (runs recorded before
    # the option); the two agree to float32 rounding (another order of the same sum)
    weight_grad: str = "hoisted"
    lstm_product: str = "xla"  # the LSTM's bfloat16 forward product: XLA's, or the packed CPU kernel (layers.packed_matmul)
    # the supervised stop loss (HParams.stop_loss_coef) in the program: without it the program is the one of the
    # runs recorded before the loss, to the bit (a term of weight 0 still moves XLA's fusions and their roundings)
    stop_loss: bool = False

    @property
    def spec(self) -> models.ModelSpec:
        return models.get(self.model)

    @property
    def model_options(self) -> models.ModelOptions:
        return models.ModelOptions(num_rows=self.env.num_rows, self_attention=self.self_attention,
                                   matmul_dtype=self.matmul_dtype, attention=self.attention,
                                   lstm_product=self.lstm_product)


@struct.dataclass
class HParams:
    """Traced hyperparameters: vmap over them for a sweep in one compiled program."""

    lr: jax.Array
    entropy_coef: jax.Array
    value_coef: jax.Array
    gamma: jax.Array
    gae_tau: jax.Array
    partial_reward_scale: jax.Array
    partial_reward: jax.Array  # () bool
    hide_target: jax.Array  # () share of training episodes whose target's own row is hidden (env.observe_state)
    lr_final_scale: jax.Array  # () the learning rate at lr_decay_episodes as a share of lr (1: constant)
    lr_decay_episodes: jax.Array  # () training episodes over which the learning rate falls linearly to that share
    entropy_floor: jax.Array  # () nats: below this batch entropy the bonus's weight rises (0: off)
    entropy_floor_coef: jax.Array  # () what the weight rises by there
    shuffle_rows: jax.Array  # () share of training episodes whose input rows are permuted (env.observe_state)
    hidden_partial_reward: jax.Array  # () bool: the partial reward in the hidden episodes (env.transition)
    failed_done_reward: jax.Array  # () the reward of a Done without the target in view (env.transition)
    vocab_targets: jax.Array  # () share of training episodes whose target is a vocabulary class (env.reset)
    stop_loss_coef: jax.Array  # () weight of the supervised stop loss (a2c_loss)
    stop_out_of_view_weight: jax.Array  # () weight of its out-of-view steps (stop_loss)
    stop_loss_decay_episodes: jax.Array  # () training episodes over which that weight falls linearly to 0 (0: held)
    adam_eps: jax.Array  # () Adam's epsilon (optimizer)

    @classmethod
    def make(cls, lr=7e-4, entropy_coef=0.01, value_coef=0.5, gamma=0.99, gae_tau=1.0, partial_reward_scale=1.0,
             partial_reward=True, hide_target=0.0, lr_final_scale=1.0, lr_decay_episodes=900_000, entropy_floor=0.0,
             entropy_floor_coef=0.1, shuffle_rows=0.0, hidden_partial_reward=True, failed_done_reward=0.0,
             vocab_targets=0.0, stop_loss_coef=0.0, stop_out_of_view_weight=1.0, stop_loss_decay_episodes=0,
             adam_eps=1e-3):
        f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        return cls(f(lr), f(entropy_coef), f(value_coef), f(gamma), f(gae_tau), f(partial_reward_scale),
                   jnp.asarray(partial_reward, bool), f(hide_target), f(lr_final_scale), f(lr_decay_episodes),
                   f(entropy_floor), f(entropy_floor_coef), f(shuffle_rows),
                   jnp.asarray(hidden_partial_reward, bool), f(failed_done_reward), f(vocab_targets),
                   f(stop_loss_coef), f(stop_out_of_view_weight), f(stop_loss_decay_episodes), f(adam_eps))

    def lr_at(self, episodes: jax.Array) -> jax.Array:
        """The learning rate after `episodes` training episodes: lr, falling linearly to lr x lr_final_scale at
        lr_decay_episodes and held there. At lr_final_scale 1 it is lr to the bit (1 - 0 x share)."""
        share = jnp.minimum(episodes.astype(jnp.float32) / self.lr_decay_episodes, 1.0)
        return self.lr * (1.0 - (1.0 - self.lr_final_scale) * share)

    def stop_loss_at(self, episodes: jax.Array) -> jax.Array:
        """The stop loss's weight after `episodes` training episodes: stop_loss_coef, falling linearly to 0 at
        stop_loss_decay_episodes and 0 after; held where that is 0 (stop_loss_coef to the bit, by a select)."""
        d = self.stop_loss_decay_episodes
        share = jnp.minimum(episodes.astype(jnp.float32) / jnp.maximum(d, 1.0), 1.0)
        return jnp.where(d > 0, self.stop_loss_coef * (1.0 - share), self.stop_loss_coef)

    def on(self, env_params: E.EnvParams) -> E.EnvParams:
        """The environment arrays with the traced settings of the environment."""
        return env_params.replace(partial_reward_scale=self.partial_reward_scale,
                                  partial_reward=self.partial_reward, hide_target=self.hide_target,
                                  hidden_partial_reward=self.hidden_partial_reward, shuffle_rows=self.shuffle_rows,
                                  failed_done_reward=self.failed_done_reward, vocab_targets=self.vocab_targets)


@struct.dataclass
class Runner:
    params: dict
    opt_state: optax.OptState
    env_state: E.EnvState
    obs: jax.Array  # the current observation, batched over N (the model's observation function: SSNet (N, n, 5))
    first: jax.Array  # (N,) the current observation starts an episode
    carry: tuple  # the model's recurrent state (LSTM (c, h)), before the reset for `first`
    prev_probs: jax.Array  # (N, 6)
    key: jax.Array
    updates: jax.Array
    episodes: jax.Array  # () int32: training episodes ended so far (the learning-rate schedule's clock)


WEIGHT_GRADS = ("hoisted", "per_step")


def optimizer(max_grad_norm, eps=1e-3):
    # Adam with amsgrad, eps 1e-3 as released (a traced HParams.adam_eps in training: the state does not depend on
    # it); the learning rate is applied outside so that it can be traced.
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), optax.scale_by_amsgrad(eps=eps))


def where_rows(mask, new, old):
    """Per environment (leading axis), `new` where `mask` holds, else `old`, over matching trees."""
    return jax.tree.map(lambda a, b: jnp.where(mask.reshape((-1,) + (1,) * (b.ndim - 1)), a, b), new, old)


def reset_where(first, tree):
    """Zero the rows of `tree` whose episode starts now (Stoix ScannedRNN style)."""
    return where_rows(first, jax.tree.map(jnp.zeros_like, tree), tree)


def gae(rewards, values, next_values, dones, gamma, tau):
    """Generalised advantage estimation over (T, N) arrays. next_values already holds V(s_{t+1}) for a
    continuing or truncated step and 0 for a terminated one; dones cut the recursion at episode ends."""
    deltas = rewards + gamma * next_values - values

    def back(acc, x):
        delta, done = x
        acc = delta + gamma * tau * (1.0 - done) * acc
        return acc, acc

    _, adv = jax.lax.scan(back, jnp.zeros_like(values[0]), (deltas, dones.astype(values.dtype)), reverse=True)
    return adv, adv + values


def stop_loss(logp, in_view, out_of_view_weight=1.0):
    """Batch-mean binary cross-entropy of Done's probability p against the target being in view (1) or not (0):
    the stop of the policy that sees the target's row, taught where the row is hidden too. The out-of-view steps
    weigh out_of_view_weight w: its minimum is then at Done's odds p / (1 - p) = P / (w (1 - P)) for a chance P
    that the target is in view, so that a policy whose actions are sampled does not take Done wherever P is
    middling. log(1 - p) is the log-sum-exp of the other actions' log-probabilities (finite wherever the logits
    are)."""
    others = jnp.concatenate([logp[..., :DONE], logp[..., DONE + 1:]], -1)
    y = in_view.astype(logp.dtype)
    return -(y * logp[..., DONE] + out_of_view_weight * (1.0 - y) * jax.nn.logsumexp(others, -1)).mean()


def a2c_loss(logits, values, actions, adv, returns, value_coef, entropy_coef, entropy_floor=0.0,
             entropy_floor_coef=0.0, in_view=None, stop_loss_coef=0.0, stop_out_of_view_weight=1.0):
    """Batch-mean A2C loss over (T, N): -log pi(a) A + value_coef * 0.5 (R - V)^2 - c * H, where c is
    entropy_coef, plus entropy_floor_coef while H < entropy_floor (a hinge: the gradient of
    c' * max(entropy_floor - H, 0) added to the bonus's), plus stop_loss_coef * stop_loss where in_view is given."""
    logp = jax.nn.log_softmax(logits)
    logp_a = jnp.take_along_axis(logp, actions[..., None], -1)[..., 0]
    entropy = -(jnp.exp(logp) * logp).sum(-1).mean()
    pg = -(logp_a * adv).mean()
    vl = 0.5 * ((returns - values) ** 2).mean()
    # At entropy_floor 0 the weight is entropy_coef to the bit (adds 0 x coef), so older runs reproduce.
    coef = entropy_coef + entropy_floor_coef * (jax.lax.stop_gradient(entropy) < entropy_floor)
    loss = pg + value_coef * vl - coef * entropy
    if in_view is not None:  # at stop_loss_coef 0 it adds 0 x a finite number: the same loss and gradient
        loss = loss + stop_loss_coef * stop_loss(logp, in_view, stop_out_of_view_weight)
    return loss, (pg, vl, entropy)


def make_train(static: StaticConfig):
    spec = static.spec
    if not spec.trainable:
        raise ValueError(f"model {spec.name!r} has no parameters to train")
    model = spec.build(static.model_options)
    tx = optimizer(static.max_grad_norm)  # for the state (init); each update builds it with the traced adam_eps
    N, T = static.num_envs, static.rollout_steps
    ecfg = model_env(static.env, spec)
    for limit in (ecfg.max_steps, ecfg.hidden_max_steps or ecfg.max_steps):
        if T > limit:  # the truncation buffer of the rollout holds one episode end per environment
            raise ValueError(f"rollout_steps={T} exceeds the episode limit {limit}")

    def policy(params, carry, obs, first, prev_probs, ctx, prepared, dropout_key=None, tap=None):
        """One step of the model after the episode-start reset. `tap`: the LSTM taps of hoisted_weight_grads;
        with them it also returns each LSTMCell's product input (else None)."""
        carry, prev_probs = reset_where(first, (carry, prev_probs))
        train = dropout_key is not None
        rngs = {"dropout": dropout_key} if train else None
        if tap is None:
            carry, logits, value = model.apply(params, carry, obs, prev_probs, ctx, prepared, train, rngs=rngs)
            return carry, logits, value, prev_probs, None
        (carry, logits, value), st = model.apply({"params": params["params"], "perturbations": tap}, carry, obs,
                                                 prev_probs, ctx, prepared, train, rngs=rngs,
                                                 mutable=["intermediates"])
        return carry, logits, value, prev_probs, st["intermediates"]

    def zero_taps(params, r: Runner, ctx):
        """For every LSTMCell of the model (found by an abstract call), zero gate taps (T, N, 4 hidden; in the
        bfloat16 model 2 hidden float32 words, layers.bf16_tap) and the zero buffer its product inputs are kept in
        over the rollout, (K, T, N) in the dtype the cell keeps."""
        def call(p):
            prepared = model.apply(p, ctx, method="prepare")
            return model.apply(p, r.carry, r.obs, r.prev_probs, ctx, prepared, mutable=["intermediates"])

        _, st = jax.eval_shape(call, params)

        def tap(xh, kernel):  # (T, N, kernel columns), or half as many float32 words of packed bfloat16
            cols = kernel.shape[1] // 2 if xh[0].dtype == jnp.uint16 else kernel.shape[1]
            return jnp.zeros((T, N, cols), jnp.float32)

        def like(inter, p):  # "xh" of a cell -> its tap "z"
            return {("z" if k == "xh" else k): (tap(v, p["kernel"]) if k == "xh" else like(v, p[k]))
                    for k, v in inter.items()}

        bufs = jax.tree.map(lambda x: jnp.zeros((x.shape[1], T, x.shape[0]), x.dtype), st["intermediates"])
        return like(st["intermediates"], params["params"]), bufs

    def init(key, hp: HParams, env_params: E.EnvParams) -> Runner:
        k_init, k_env, key = jax.random.split(key, 3)
        carry = spec.initial_carry(N)
        env_params = hp.on(env_params)
        env_state, obs = jax.vmap(E.reset, in_axes=(None, None, 0))(ecfg, env_params, jax.random.split(k_env, N))
        params = model.init(k_init, carry, obs, jnp.zeros((N, NUM_ACTIONS)), env_params.extra)
        return Runner(params=params, opt_state=tx.init(params), env_state=env_state, obs=obs,
                      first=jnp.ones(N, bool), carry=carry, prev_probs=jnp.zeros((N, NUM_ACTIONS)), key=key,
                      updates=jnp.zeros((), jnp.int32), episodes=jnp.zeros((), jnp.int32))

    def update(runner: Runner, hp: HParams, env_params: E.EnvParams):
        env_params = hp.on(env_params)
        sg = jax.lax.stop_gradient

        def rollout_loss(params, taps, bufs0):
            """The rollout itself is differentiated: its forward pass serves the loss (no second pass).
            Gradients flow through the LSTM carry over the T steps, from the rollout's initial carry.
            taps, bufs0: None, or the zero gate taps of hoisted_weight_grads (their gradient is the gate cotangent)
            and the buffers that keep the LSTM product's inputs (zero_taps)."""
            ctx = env_params.extra
            prepared = model.apply(params, ctx, method="prepare")  # once per update, not per step

            def env_step(c, xs):
                r, acc, tb, bufs = c
                tap, t = xs if xs is not None else (None, None)
                key, k_act, k_env = jax.random.split(r.key, 3)
                k_drop = jax.random.fold_in(k_act, 1) if spec.dropout else None
                carry, logits, value, pp, xh = policy(params, r.carry, r.obs, r.first, r.prev_probs, ctx, prepared,
                                                      k_drop, tap)
                action = jax.random.categorical(k_act, sg(logits))
                probs = jax.nn.softmax(sg(logits))
                env_state, obs, reward, done, info = jax.vmap(E.step, in_axes=(None, None, 0, 0, 0, None))(
                    ecfg, env_params, r.env_state, action, E.reset_words(k_env, N), True)
                # Keep what V of a truncated episode's last state needs (its observation before the auto-reset);
                # it is evaluated once per rollout below, not at every step for every environment.
                trunc = info["truncated"]
                tb = where_rows(trunc, (sg(carry), info["terminal_obs"], probs), tb)
                tr = {"logits": logits, "value": value, "action": action, "reward": reward, "done": done,
                      "terminated": info["terminated"], "truncated": trunc}
                if static.stop_loss:
                    tr["in_view"] = info["in_view"]
                if tap is not None:  # x_t^T into column block t: the rollout's (K, T x N) operand, no transpose after
                    bufs = jax.tree.map(lambda b, x: jax.lax.dynamic_update_slice(b, sg(x).T[:, None], (0, t, 0)),
                                        bufs, xh)
                d = done.astype(jnp.float32)
                acc = {"episodes": acc["episodes"] + d.sum(), "successes": acc["successes"] + info["success"].sum(),
                       "spl": acc["spl"] + (info["spl"] * d).sum(),
                       "length": acc["length"] + (info["length"] * d).sum(), "reward": acc["reward"] + reward.sum()}
                r = r.replace(env_state=env_state, obs=obs, first=done, carry=carry, prev_probs=probs, key=key)
                return (r, acc, tb, bufs), tr

            zero = jnp.zeros((), jnp.float32)
            acc0 = {k: zero for k in ("episodes", "successes", "spl", "length", "reward")}
            tb0 = (runner.carry, runner.obs, runner.prev_probs)  # placeholders of the right shapes
            xs = None if taps is None else (taps, jnp.arange(T))
            (r, acc, tb, bufs), tr = jax.lax.scan(env_step, (runner, acc0, tb0, bufs0), xs, length=T)
            r = r.replace(carry=sg(r.carry))
            _, _, last_value, _, _ = policy(sg(params), r.carry, r.obs, r.first, r.prev_probs, ctx, sg(prepared))
            # One truncation per environment at most: T <= max_steps (checked in make_train).
            _, _, v_term = model.apply(sg(params), *tb, ctx, sg(prepared))
            values = tr["value"]
            following = jnp.concatenate([sg(values[1:]), last_value[None]])
            next_values = jnp.where(tr["truncated"], v_term[None], jnp.where(tr["terminated"], 0.0, following))
            adv, returns = sg(gae(tr["reward"], sg(values), next_values, tr["done"], hp.gamma, hp.gae_tau))
            loss, (pg, vl, entropy) = a2c_loss(tr["logits"], values, tr["action"], adv, returns, hp.value_coef,
                                               hp.entropy_coef, hp.entropy_floor, hp.entropy_floor_coef,
                                               tr.get("in_view"), hp.stop_loss_at(runner.episodes),
                                               hp.stop_out_of_view_weight)
            return loss, (r, acc, pg, vl, entropy, bufs)

        taps, bufs0 = None, None
        if static.weight_grad == "hoisted":
            taps, bufs0 = zero_taps(runner.params, runner, env_params.extra)
        (loss, (r, acc, pg, vl, ent, xh)), (grads, dz) = jax.value_and_grad(rollout_loss, (0, 1), has_aux=True)(
            runner.params, taps, bufs0)
        if taps is not None:
            grads = {**grads, "params": hoisted_weight_grads(grads["params"], xh, dz)}
        updates, opt_state = optimizer(static.max_grad_norm, hp.adam_eps).update(grads, runner.opt_state, runner.params)
        lr = hp.lr_at(runner.episodes)
        params = optax.apply_updates(runner.params, jax.tree.map(lambda u: -lr * u, updates))
        r = r.replace(params=params, opt_state=opt_state, updates=runner.updates + 1,
                      episodes=runner.episodes + acc["episodes"].astype(jnp.int32))
        metrics = dict(acc, steps=jnp.asarray(N * T, jnp.float32), loss=loss, policy_loss=pg, value_loss=vl,
                       entropy=ent, grad_norm=optax.tree.norm(grads), updates=jnp.ones((), jnp.float32))
        return r, metrics

    def chunk(runner: Runner, hp: HParams, env_params: E.EnvParams, num_updates: int = static.updates_per_call):
        """`num_updates` updates in one scan; metrics summed over them (divide by `updates` for means)."""

        def body(r, _):
            r, m = update(r, hp, env_params)
            return r, m

        runner, ms = jax.lax.scan(body, runner, None, length=num_updates)
        return runner, jax.tree.map(lambda x: x.sum(0), ms)

    def train(key, hp: HParams, env_params: E.EnvParams, num_updates: int):
        """The whole training as one pure function: vmap it over keys and hyperparameters for a sweep."""
        runner = init(key, hp, env_params)
        return chunk(runner, hp, env_params, num_updates)

    return init, update, chunk, train, model


def hoisted_weight_grads(grads, xh, dz):
    """Add each LSTMCell's kernel gradient, sum_t [x_t, h_t]^T dz_t, as one product over the T x N rows of the
    rollout: xh (K, T, N) as the cell kept it (bfloat16 bits in the bfloat16 model), dz the gate cotangent
    (T, N, 4H), or in the bfloat16 model (T, N, 2H) as layers.pack_bf16 carries it, rounded to bfloat16 as
    bf16_matmul's backward rounds it; sums in float32."""
    out = dict(grads)
    for k, sub in dz.items():
        if k != "z":
            out[k] = hoisted_weight_grads(grads[k], xh[k], sub)
            continue
        (x,) = xh["xh"]
        # (K, TN) left operand as kept, no transpose for XLA to fold into the product: XLA:CPU runs a bfloat16
        # product contracted over the left operand's major axis in float32 (models.layers.bf16_matmul)
        xt, g = x.reshape(x.shape[0], -1), sub.reshape(-1, sub.shape[-1])
        if x.dtype == jnp.uint16:
            xt, g = from_bits(xt), unpack_bf16(g)
        out["kernel"] = grads["kernel"] + jax.lax.dot_general(xt, g, (((1,), (0,)), ((), ())),
                                                              preferred_element_type=jnp.float32)
    return out


def model_env(env_cfg: E.EnvConfig, spec: models.ModelSpec) -> E.EnvConfig:
    """The environment config with the model's observation function and partial reward."""
    return dataclasses.replace(env_cfg, observation=spec.observation, partial=spec.partial_reward)


def runner_shardings(runner: Runner, mesh) -> Runner:
    """Data parallelism with jax.sharding: the environment batch (every per-env array) is split over the
    mesh's `data` axis, parameters and optimizer state are replicated. Under jit, GSPMD then runs each
    device's environments locally and all-reduces the batch-mean gradients, so one program serves one
    device, several, or several hosts (after `jax.distributed.initialize()`, with a mesh over all devices).
    Build the EnvConfig with observe="xla" for such a run (train does): GSPMD cannot split the CPU
    observation kernel's batch and would gather it to every device. Returns the sharding of every leaf."""
    from jax.sharding import NamedSharding, PartitionSpec

    batch = NamedSharding(mesh, PartitionSpec("data"))
    replicated = NamedSharding(mesh, PartitionSpec())
    every = lambda tree, s: jax.tree.map(lambda _: s, tree)  # noqa: E731
    return runner.replace(params=every(runner.params, replicated), opt_state=every(runner.opt_state, replicated),
                          env_state=every(runner.env_state, batch), obs=every(runner.obs, batch),
                          first=every(runner.first, batch), carry=every(runner.carry, batch),
                          prev_probs=every(runner.prev_probs, batch), key=every(runner.key, replicated),
                          updates=every(runner.updates, replicated), episodes=every(runner.episodes, replicated))


def shard_runner(runner: Runner, mesh) -> Runner:
    """The runner placed as `runner_shardings` says."""
    return jax.tree.map(jax.device_put, runner, runner_shardings(runner, mesh))


def data_mesh(num_devices: int | None = None):
    """A `data` mesh over the first `num_devices` devices of every process (None: all of them)."""
    by_process: dict[int, list] = {}
    for d in jax.devices():
        by_process.setdefault(d.process_index, []).append(d)
    devices = [d for p in sorted(by_process) for d in by_process[p][:num_devices or None]]
    return jax.sharding.Mesh(devices, ("data",))
