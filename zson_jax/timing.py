"""Timing helpers shared by the commands and experiments: compile apart from running, best of a few calls,
the machine's matrix-product rate, the CPU it runs on."""

from __future__ import annotations

import platform
import time
from functools import lru_cache

import jax
import jax.numpy as jnp


def best_time(compiled, *args, repeats=3, with_output=False):
    """The fastest of `repeats` calls after a warm-up call, in seconds; with_output: (that, the warm-up call's
    output), for a caller that also reads what the call returns."""
    out = jax.block_until_ready(compiled(*args))
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        best = min(best, time.perf_counter() - t)
    return (best, out) if with_output else best


def timed(fn, *args, repeats=3):
    t = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t
    return compiled, compile_s, best_time(compiled, *args, repeats=repeats)


def matmul_gflops(n: int, repeats: int, dtype=jnp.float32) -> float:
    """An n^3 matrix product; for bfloat16 with float32 accumulation and result, the form the model uses."""
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32).astype(dtype)
    _, _, dt = timed(lambda x: jnp.dot(x, x, preferred_element_type=jnp.float32), a, repeats=repeats)
    return 2 * n ** 3 / dt / 1e9


# The CPU features that decide how fast (and, through the products' summation order, with which bits) a run goes.
CPU_FEATURES = ("amx_bf16", "avx512_bf16", "avx512f", "avx2", "fma")


@lru_cache(maxsize=1)
def _cpuinfo() -> dict:
    """The first processor's fields of Linux's /proc/cpuinfo ({} elsewhere); read once per process."""
    try:
        with open("/proc/cpuinfo") as f:
            first = f.read().split("\n\n")[0]
    except OSError:
        return {}
    return {k.strip(): v.strip() for k, v in (ln.split(":", 1) for ln in first.splitlines() if ":" in ln)}


def cpu_flags() -> str:
    """The CPU's feature flags as the kernel lists them (elsewhere the platform's processor string)."""
    return _cpuinfo().get("flags", platform.processor())


# The features whose bfloat16 products run in hardware; without them XLA emulates bfloat16, slower than float32.
BF16_UNITS = ("amx_bf16", "avx512_bf16")


def preferred_matmul_dtype() -> str:
    """What matmul_dtype=auto takes on this machine: bfloat16 on an accelerator or on a CPU with bfloat16 units,
    float32 on a CPU without them, where float32 trains faster (docs/performance.md has the figures)."""
    if jax.default_backend() != "cpu":
        return "bfloat16"
    return "bfloat16" if set(BF16_UNITS) & set(cpu_flags().split()) else "float32"


def cpu_info() -> dict:
    """The CPU's model name and which of CPU_FEATURES it has."""
    flags = set(cpu_flags().split())
    return {"model": _cpuinfo().get("model name", platform.processor()),
            "features": [f for f in CPU_FEATURES if f in flags]}
