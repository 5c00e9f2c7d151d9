"""SSNet (SPEC section 6): single-head self-attention over the n x 5 input, then LSTM 512 actor-critic."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from zson_jax.scenes import NUM_ACTIONS

HIDDEN = 512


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
        carry, h = nn.OptimizedLSTMCell(self.hidden, name="lstm")(carry, x)
        logits = nn.Dense(NUM_ACTIONS, name="actor")(h)
        value = nn.Dense(1, name="critic")(h)[:, 0]
        return carry, logits, value

    @staticmethod
    def initial_carry(batch: int, hidden: int = HIDDEN):
        z = jnp.zeros((batch, hidden), jnp.float32)
        return (z, z)
