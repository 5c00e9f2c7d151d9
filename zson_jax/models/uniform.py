"""The paper's Random baseline: uniform actions (zero logits), no parameters, no observation."""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from zson_jax.actions import NUM_ACTIONS
from zson_jax.models.base import ModelOptions, Policy


class Uniform(Policy):
    @nn.compact
    def __call__(self, carry, obs, prev_probs, ctx=None, prepared=None, train=False):
        b = prev_probs.shape[0]
        return carry, jnp.zeros((b, NUM_ACTIONS)), jnp.zeros((b,))


def build(opts: ModelOptions) -> Uniform:
    return Uniform()


def no_carry(batch: int):
    return ()


def forward_flops(opts: ModelOptions) -> int:
    return 0


def no_observation(cfg, params, pose, target):
    """Random actions look at nothing: a scalar placeholder keeps the rollout's shapes simple."""
    return jnp.zeros((), jnp.float32)
