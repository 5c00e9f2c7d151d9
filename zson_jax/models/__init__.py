"""The model registry: `model=` names -> ModelSpec. Adding a model is a module and one line below."""

from __future__ import annotations

from zson_jax.errors import UserError, closest
from zson_jax.models import mjolnir, ssnet, uniform, zs_baseline
from zson_jax.models.base import ModelOptions, ModelSpec, Policy
from zson_jax.models.layers import MATMUL_DTYPES

MODELS: dict[str, ModelSpec] = {s.name: s for s in (
    ModelSpec("ssnet", "SSNet", ssnet.build, ssnet.forward_flops),
    ModelSpec("zs_baseline", "ZS-Baseline", zs_baseline.build, zs_baseline.forward_flops,
              observation=zs_baseline.grid_observation, tables=zs_baseline.tables, dropout=True),
    ModelSpec("mjolnir", "MJOLNIR-o", mjolnir.build, mjolnir.forward_flops,
              partial_reward=mjolnir.hierarchical_reward, tables=mjolnir.tables),
    ModelSpec("random", "Random", uniform.build, uniform.forward_flops, observation=uniform.no_observation,
              initial_carry=uniform.no_carry, trainable=False),
)}


def get(name: str) -> ModelSpec:
    if name not in MODELS:
        raise UserError(f"unknown model {name!r}: models are {', '.join(MODELS)}" + closest(name, MODELS))
    return MODELS[name]


__all__ = ["MODELS", "MATMUL_DTYPES", "ModelOptions", "ModelSpec", "Policy", "get"]
