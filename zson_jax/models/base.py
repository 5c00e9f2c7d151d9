"""What every model is: a flax module with one calling convention, and a `ModelSpec` that tells the rest of
the program what the model needs from the environment (its observation function, its partial reward, the
per-split tables both read) and how it is counted (FLOPs). `zson_jax.models` holds the registry."""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import flax.linen as nn

from zson_jax import env as E
from zson_jax.models.layers import lstm_carry


@dataclasses.dataclass(frozen=True)
class ModelOptions:
    """The settings a model is built with (static: they fix shapes or code paths)."""

    num_rows: int  # detection rows after unseen removal (97, 93, 101, ...)
    self_attention: bool = True  # SSNet's ablation switch; the other models take only True
    matmul_dtype: str = "float32"  # precision of the large products (models.layers.bf16_matmul)
    attention: str = "xla"  # SSNet's self-attention: "xla" or "kernel" (models.layers.attend_kernel)
    lstm_product: str = "xla"  # the LSTM's bfloat16 product: "xla" or "kernel" (models.layers.packed_matmul)


class Policy(nn.Module):
    """The calling convention of every model:
    `__call__(carry, obs, prev_probs, ctx, prepared, train) -> (carry, logits (B, 6), value (B,))` over a batch
    of B environments; obs is what the spec's observation function gives (batched), prev_probs the previous
    step's action probabilities (zeros at an episode start), ctx the per-split tables (EnvParams.extra).
    `prepare(ctx)` computes, from the parameters and ctx alone, what every step would otherwise recompute; the
    trainer calls it once per update (outside the rollout's scan) and passes the result as `prepared`."""

    def prepare(self, ctx):
        return None


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    name: str  # the `model=` value
    label: str  # its row in the tables
    build: Callable[[ModelOptions], Policy]
    flops: Callable[[ModelOptions], int]  # multiply-adds x 2 of one forward step for one environment
    observation: Callable = E.rows_observation  # (EnvConfig, EnvParams, pose, target) -> obs of one env
    partial_reward: Callable = E.semantic_reward  # (EnvParams, state, next_pose) -> (gain, value, state)
    tables: Callable[..., dict] | None = None  # (bank, split, glove_path, package) -> EnvParams.extra
    initial_carry: Callable[[int], Any] = lstm_carry  # batch -> the recurrent state at an episode start
    trainable: bool = True
    dropout: bool = False  # draws a "dropout" key in training
