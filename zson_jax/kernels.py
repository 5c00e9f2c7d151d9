"""Hand-written CPU kernels, built on first use and called through XLA's FFI.

Two: the SSNet observation (csrc/observe.cc; env.observe explains the layout and keeps the XLA path, which
GPUs and sharded runs use) and SSNet's self-attention, forward and backward (csrc/attend.cc; models.layers
holds the XLA formulation and picks between them). Each source is compiled once per machine with the system's C++
compiler (`$CXX`, else `c++`) against the FFI headers that jaxlib ships, into the scene bank's cache
(`scenes.cache_dir()`: `$ZSON_CACHE`, else ~/.cache/zson_jax), named by a hash of the source, jaxlib's
version and the flags, so that an edit or an upgrade rebuilds it. Where no compiler is found or the build
fails, observe=auto says why on one stderr line and falls back to the XLA path (the observations are the
same bits either way); observe=kernel is then an error.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from functools import lru_cache
from importlib import resources
from pathlib import Path

import jax
import jax.numpy as jnp

from zson_jax.scenes import cache_dir
from zson_jax.timing import cpu_flags

OBSERVE_TARGET = "zson_observe"
ATTEND_FORWARD, ATTEND_BACKWARD = "zson_attend_forward", "zson_attend_backward"
ATTEND_BACKWARD_WEIGHTS = "zson_attend_backward_weights"
FLAGS = ["-O3", "-std=c++17", "-shared", "-fPIC", "-w"]  # no -march: the cache may be shared between hosts
# the attention's reductions vectorized (omp simd, no OpenMP runtime), its products fused, for this host's vector
# units (its library is keyed by the CPU's feature flags too, so another host builds its own)
ATTEND_FLAGS = ["-fopenmp-simd", "-ffp-contract=fast", "-march=native", "-mprefer-vector-width=512"]


def _build(src: Path, extra: tuple[str, ...] = ()) -> Path:
    import jaxlib

    cxx = os.environ.get("CXX", "c++")
    if shutil.which(cxx) is None:
        raise RuntimeError(f"no C++ compiler ({cxx!r} not found; set CXX)")
    flags = FLAGS + list(extra)
    key = hashlib.sha256(src.read_bytes() + jaxlib.__version__.encode() + " ".join([cxx] + flags).encode()
                         + (cpu_flags().encode() if "-march=native" in flags else b""))
    lib = cache_dir() / f"{src.stem}-{key.hexdigest()[:16]}.so"
    if lib.exists():
        return lib
    lib.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=lib.parent)  # build beside, then rename: no torn file
    os.close(fd)
    try:
        cmd = [cxx, *flags, f"-I{jax.ffi.include_dir()}", str(src), "-o", tmp]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            last = (res.stderr.strip().splitlines() or ["?"])[-1]
            raise RuntimeError(f"{cxx} failed on {src.name}: {last}")
        os.replace(tmp, lib)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return lib


@lru_cache(maxsize=None)
def unavailable_reason() -> str | None:
    """None once the observation kernel is built and registered (the first call builds it), else why not."""
    try:
        with resources.as_file(resources.files("zson_jax") / "csrc" / "observe.cc") as src:
            lib = ctypes.CDLL(str(_build(Path(src))))
        jax.ffi.register_ffi_target(OBSERVE_TARGET, jax.ffi.pycapsule(lib.ZsonObserve), platform="cpu")
    except (OSError, RuntimeError) as e:
        return str(e)
    return None


@lru_cache(maxsize=None)
def warn_unavailable(reason: str, what: str = "observation kernel") -> None:
    """One stderr line per process when observe=auto or attention=auto falls back to the XLA path."""
    same = "same results" if what == "observation kernel" else "equal to float32 rounding"
    print(f"zson_jax: {what} unavailable ({reason}); using the XLA path, {same}", file=sys.stderr)


def observe(pose, target, det_offset, det_row, det_feat, obs_template):
    """(num_rows, 5) observation of one pose (vmap it; the batch reaches the kernel whole). The tables must
    not be vmapped over, and pose and target batched alike or one of them not at all (else the kernel says
    to use observe=xla)."""
    _ready(unavailable_reason, "observation kernel")  # builds and registers it, if this is the first use
    n = obs_template.shape[-2]
    shape = jnp.broadcast_shapes(pose.shape, target.shape) + (n, 5)
    call = jax.ffi.ffi_call(OBSERVE_TARGET, jax.ShapeDtypeStruct(shape, jnp.float32), vmap_method="expand_dims")
    return call(pose.astype(jnp.int32), target.astype(jnp.int32), det_offset, det_row, det_feat, obs_template)


@lru_cache(maxsize=None)
def attend_unavailable_reason() -> str | None:
    """None once the attention kernels are built and registered (the first call builds them), else why not."""
    try:
        with resources.as_file(resources.files("zson_jax") / "csrc" / "attend.cc") as src:
            lib = ctypes.CDLL(str(_build(Path(src), tuple(ATTEND_FLAGS))))
        jax.ffi.register_ffi_target(ATTEND_FORWARD, jax.ffi.pycapsule(lib.ZsonAttendForward), platform="cpu")
        jax.ffi.register_ffi_target(ATTEND_BACKWARD, jax.ffi.pycapsule(lib.ZsonAttendBackward), platform="cpu")
        jax.ffi.register_ffi_target(ATTEND_BACKWARD_WEIGHTS, jax.ffi.pycapsule(lib.ZsonAttendBackwardWeights),
                                    platform="cpu")
    except (OSError, RuntimeError, AttributeError) as e:
        return str(e)
    return None


def _ready(reason_of, what: str) -> None:
    reason = reason_of()
    if reason:
        raise RuntimeError(f"{what} unavailable: {reason}")


def attend_forward(x, w):
    """softmax(q k^T) v with q, k, v = x w[..., 0], x w[..., 1], x w[..., 2] over (..., n, d) float32 inputs
    (every leading axis a batch of independent environments) and (..., 3, d, d) weights (leading axes: those
    of x's first, each weight set for an equal share of the environments), and each row's log-sum-exp of its
    scores, (..., n), from which attend_backward recomputes the weights."""
    _ready(attend_unavailable_reason, "attention kernel")
    out = (jax.ShapeDtypeStruct(x.shape, jnp.float32), jax.ShapeDtypeStruct(x.shape[:-1], jnp.float32))
    call = jax.ffi.ffi_call(ATTEND_FORWARD, out, vmap_method="broadcast_all")
    return call(x, w)


def attend_backward(x, w, y, lse, dy):
    """(dx, dw) of attend_forward at (x, w), whose outputs were (y, lse), for the output cotangent dy; dw
    summed over each weight set's environments in their order (the same bits for any thread schedule)."""
    _ready(attend_unavailable_reason, "attention kernel")
    call = jax.ffi.ffi_call(ATTEND_BACKWARD, (jax.ShapeDtypeStruct(x.shape, jnp.float32),
                                              jax.ShapeDtypeStruct(w.shape, jnp.float32)),
                            vmap_method="broadcast_all")
    return call(x, w, y, lse, dy)


def attend_backward_weights(x, w, y, lse, dy):
    """dw alone, as attend_backward's, for an input that takes no gradient (SSNet's observations): the keys out of
    view (inputs 0 but the last) then run as scalars per row, four products per pair where a general key takes 25."""
    _ready(attend_unavailable_reason, "attention kernel")
    call = jax.ffi.ffi_call(ATTEND_BACKWARD_WEIGHTS, jax.ShapeDtypeStruct(w.shape, jnp.float32),
                            vmap_method="broadcast_all")
    return call(x, w, y, lse, dy)
