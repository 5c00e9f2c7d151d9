"""SSNet (SPEC section 6): single-head self-attention over the n x 5 input, then LSTM 512 actor-critic."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from zson_jax.scenes import NUM_ACTIONS

HIDDEN = 512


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


class LSTMCell(nn.Module):
    """torch.nn.LSTMCell with one fused kernel over [x, h] (gate order i, f, g, o). Written out rather than
    flax's cell: its orthogonal recurrent init (a QR) hangs XLA:CPU when vmapped for sweeps (jax 0.10.2)."""

    hidden: int

    @nn.compact
    def __call__(self, carry, x):
        c, h = carry
        kernel = self.param("kernel", torch_uniform(self.hidden), (x.shape[-1] + self.hidden, 4 * self.hidden))
        bias = self.param("bias", nn.initializers.zeros, (4 * self.hidden,))  # SAVN zero-fills LSTM biases
        z = jnp.concatenate([x, h], -1) @ kernel + bias
        i, f, g, o = jnp.split(z, 4, axis=-1)
        c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
        h = jax.nn.sigmoid(o) * jnp.tanh(c)
        return (c, h), h


class SSNet(nn.Module):
    self_attention: bool = True
    hidden: int = HIDDEN

    @nn.compact
    def __call__(self, carry, obs, prev_probs):
        """carry: LSTM (c, h) each (B, hidden); obs (B, n, 5); prev_probs (B, 6).
        Returns (carry, logits (B, 6), value (B,))."""
        if self.self_attention:
            # As released: Q, K, V = Linear(5, 5, no bias); softmax(Q K^T) V, no scaling, residual or norm.
            q = nn.Dense(5, use_bias=False, name="query")(obs)
            k = nn.Dense(5, use_bias=False, name="key")(obs)
            v = nn.Dense(5, use_bias=False, name="value")(obs)
            att = jax.nn.softmax(jnp.einsum("bnd,bmd->bnm", q, k), axis=-1)
            x = jnp.einsum("bnm,bmd->bnd", att, v)
        else:
            x = obs
        x = jnp.concatenate([x.reshape(x.shape[0], -1), prev_probs], -1)
        carry, h = LSTMCell(self.hidden, name="lstm")(carry, x)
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
