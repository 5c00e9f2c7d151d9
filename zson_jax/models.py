"""SSNet (SPEC section 6): single-head self-attention over the n x 5 input, then LSTM 512 actor-critic."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from zson_jax.scenes import NUM_ACTIONS

HIDDEN = 512
MATMUL_DTYPES = ("float32", "bfloat16")


@jax.custom_vjp
def bf16_matmul(x, w):
    """x @ w with bfloat16 operands and float32 accumulation and result, backward likewise (the cotangent is
    rounded to bfloat16 for the two gradient products). XLA:CPU runs this form on the AMX units through
    YNNPACK, 3.5x (the LSTM's 256 x 983 x 2048) to 5.6x (2048^3) its float32 product here; a bfloat16
    *result* (plain bf16 @ bf16) is no faster than float32.
    Autodiff of the mixed form would run the backward products in float32, hence the hand-written rule."""
    return _bf16_dot(x, w)


def _bf16_dot(a, b, contract=((1,), (0,))):
    return jax.lax.dot_general(a.astype(jnp.bfloat16), b.astype(jnp.bfloat16), (contract, ((), ())),
                               preferred_element_type=jnp.float32)


def _bf16_matmul_fwd(x, w):
    xb, wb = x.astype(jnp.bfloat16), w.astype(jnp.bfloat16)
    # x^T is kept in (k, m) layout for the weight gradient: XLA:CPU takes a bfloat16 product with a transposed
    # left operand back to float32 (measured), and the barrier keeps the transpose from being folded away.
    return _bf16_dot(xb, wb), (jax.lax.optimization_barrier(xb.T), wb)


def _bf16_matmul_bwd(res, g):
    xt, wb = res
    gb = g.astype(jnp.bfloat16)
    return _bf16_dot(gb, wb, ((1,), (1,))), _bf16_dot(xt, gb)


bf16_matmul.defvjp(_bf16_matmul_fwd, _bf16_matmul_bwd)


def torch_uniform(fan_in):
    """PyTorch's default LSTMCell init, U(-1/sqrt(hidden), 1/sqrt(hidden)), as in the released model."""
    def init(key, shape, dtype=jnp.float32):
        b = 1.0 / jnp.sqrt(fan_in)
        return jax.random.uniform(key, shape, dtype, -b, b)
    return init


def norm_col_init(std):
    """SAVN's norm_col_init: Gaussian columns scaled to norm `std` (0.01 for the actor, 1.0 for the critic)."""
    def init(key, shape, dtype=jnp.float32):
        w = jax.random.normal(key, shape, dtype)
        return w * std / jnp.sqrt(jnp.sum(w ** 2, axis=0, keepdims=True))
    return init


def _attention_weights(q, k):
    return jax.nn.softmax(jnp.einsum("bnd,bmd->bnm", q, k), axis=-1)


@jax.custom_vjp
def attend(q, k, v):
    """softmax(Q K^T) V over (B, n, d) arrays. The backward recomputes the (B, n, n) weights rather than
    keeping them for every rollout step (that store, its zero fill and its reads were an eighth of a training
    step, and most of its memory), and takes the transposed products through explicit transposes (5% faster
    on XLA:CPU than contracting over the major axis). Attention as a whole is 1.5x faster."""
    return jnp.einsum("bnm,bmd->bnd", _attention_weights(q, k), v)


def _attend_fwd(q, k, v):
    y = attend(q, k, v)
    return y, (q, k, v, y)


def _attend_bwd(res, dy):
    q, k, v, y = res
    p = _attention_weights(q, k)
    dp = jnp.einsum("bnd,bmd->bnm", dy, v)
    ds = p * (dp - (dy * y).sum(-1, keepdims=True))  # softmax backward; sum_m p dp = dy . y
    dq = jnp.einsum("bnm,bmd->bnd", ds, k)
    dk = jnp.einsum("bmn,bnd->bmd", ds.transpose(0, 2, 1), q)
    dv = jnp.einsum("bmn,bnd->bmd", p.transpose(0, 2, 1), dy)
    return dq, dk, dv


attend.defvjp(_attend_fwd, _attend_bwd)


class LSTMCell(nn.Module):
    """torch.nn.LSTMCell with one fused kernel over [x, h] (gate order i, f, g, o). Written out rather than
    flax's cell: its orthogonal recurrent init (a QR) hangs XLA:CPU when vmapped for sweeps (jax 0.10.2)."""

    hidden: int
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, carry, x):
        c, h = carry
        kernel = self.param("kernel", torch_uniform(self.hidden), (x.shape[-1] + self.hidden, 4 * self.hidden))
        bias = self.param("bias", nn.initializers.zeros, (4 * self.hidden,))  # SAVN zero-fills LSTM biases
        xh = jnp.concatenate([x, h], -1)
        z = (bf16_matmul(xh, kernel) if self.matmul_dtype == "bfloat16" else xh @ kernel) + bias
        i, f, g, o = jnp.split(z, 4, axis=-1)
        c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
        h = jax.nn.sigmoid(o) * jnp.tanh(c)
        return (c, h), h


class SSNet(nn.Module):
    self_attention: bool = True
    hidden: int = HIDDEN
    matmul_dtype: str = "float32"  # of the LSTM's product, 95% of the FLOPs (see bf16_matmul)

    @nn.compact
    def __call__(self, carry, obs, prev_probs):
        """carry: LSTM (c, h) each (B, hidden); obs (B, n, 5); prev_probs (B, 6).
        Returns (carry, logits (B, 6), value (B,))."""
        if self.self_attention:
            # As released: Q, K, V = Linear(5, 5, no bias); softmax(Q K^T) V, no scaling, residual or norm.
            q = nn.Dense(5, use_bias=False, name="query")(obs)
            k = nn.Dense(5, use_bias=False, name="key")(obs)
            v = nn.Dense(5, use_bias=False, name="value")(obs)
            x = attend(q, k, v)
        else:
            x = obs
        x = jnp.concatenate([x.reshape(x.shape[0], -1), prev_probs], -1)
        carry, h = LSTMCell(self.hidden, self.matmul_dtype, name="lstm")(carry, x)
        logits = nn.Dense(NUM_ACTIONS, kernel_init=norm_col_init(0.01), bias_init=nn.initializers.zeros,
                          name="actor")(h)
        value = nn.Dense(1, kernel_init=norm_col_init(1.0), bias_init=nn.initializers.zeros, name="critic")(h)[:, 0]
        return carry, logits, value

    @staticmethod
    def initial_carry(batch: int, hidden: int = HIDDEN):
        z = jnp.zeros((batch, hidden), jnp.float32)
        return (z, z)


def forward_flops(n: int, self_attention: bool = True, hidden: int = HIDDEN) -> int:
    """Multiply-adds x 2 of one SSNet forward step for one environment (n input rows)."""
    att = (3 * n * 5 * 5 + 2 * n * n * 5) * 2 if self_attention else 0
    lstm = (5 * n + NUM_ACTIONS + hidden) * 4 * hidden * 2
    heads = hidden * (NUM_ACTIONS + 1) * 2
    return att + lstm + heads
