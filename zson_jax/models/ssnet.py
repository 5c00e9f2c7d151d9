"""SSNet (SPEC section 6): single-head self-attention over the n x 5 input, then LSTM 512 actor-critic."""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from zson_jax.actions import NUM_ACTIONS
from zson_jax.models.base import ModelOptions, Policy
from zson_jax.models.layers import (HIDDEN, DenseKernel, LSTMCell, actor_critic, attend, attend_kernel, lstm_flops,
                                    packed_lstm)


class SSNet(Policy):
    self_attention: bool = True
    hidden: int = HIDDEN
    matmul_dtype: str = "float32"  # of the LSTM's product, 95% of the FLOPs (see bf16_matmul)
    attention: str = "xla"  # layers.ATTENTION_IMPLS: the XLA formulation or the CPU kernel
    lstm_product: str = "xla"  # layers.LSTM_PRODUCTS

    def prepare(self, ctx):
        return packed_lstm(self, self.lstm_product)

    @nn.compact
    def __call__(self, carry, obs, prev_probs, ctx=None, prepared=None, train=False):
        """carry: LSTM (c, h) each (B, hidden); obs (B, n, 5); prev_probs (B, 6).
        Returns (carry, logits (B, 6), value (B,))."""
        if self.self_attention:
            # As released: Q, K, V = Linear(5, 5, no bias); softmax(Q K^T) V, no scaling, residual or norm.
            if self.attention == "kernel":  # the projections inside the kernel; the same parameters as Dense's
                w = jnp.stack([DenseKernel(5, name=name)(obs.shape[-1]) for name in ("query", "key", "value")])
                x = attend_kernel(obs, w)
            else:
                q = nn.Dense(5, use_bias=False, name="query")(obs)
                k = nn.Dense(5, use_bias=False, name="key")(obs)
                v = nn.Dense(5, use_bias=False, name="value")(obs)
                x = attend(q, k, v)
        else:
            x = obs
        x = jnp.concatenate([x.reshape(x.shape[0], -1), prev_probs], -1)
        carry, h = LSTMCell(self.hidden, self.matmul_dtype, name="lstm")(carry, x, (prepared or {}).get("lstm"))
        logits, value = actor_critic(h)
        return carry, logits, value


def build(opts: ModelOptions) -> SSNet:
    return SSNet(self_attention=opts.self_attention, matmul_dtype=opts.matmul_dtype, attention=opts.attention,
                 lstm_product=opts.lstm_product)


def forward_flops(opts: ModelOptions) -> int:
    """Multiply-adds x 2 of one SSNet forward step for one environment (n input rows)."""
    n = opts.num_rows
    att = (3 * n * 5 * 5 + 2 * n * n * 5) * 2 if opts.self_attention else 0
    return att + lstm_flops(5 * n + NUM_ACTIONS)
