"""Hand-written CPU kernels, built on first use and called through XLA's FFI.

Three: the SSNet observation (csrc/observe.cc; env.observe explains the layout and keeps the XLA path, which
GPUs and sharded runs use), SSNet's self-attention, forward and backward (csrc/attend.cc; models.layers
holds the XLA formulation and picks between them), and the LSTM's bfloat16 input product for a few rows over
a kernel packed once per update (csrc/product.cc; models.layers.packed_matmul). Each source is compiled once per machine with the system's C++
compiler (`$CXX`, else `c++`) against the FFI headers that jaxlib ships, into the scene bank's cache
(`scenes.cache_dir()`: `$ZSON_CACHE`, else ~/.cache/zson_jax), named by a hash of the source, jaxlib's
version and the flags, so that an edit or an upgrade rebuilds it; both at the first use of either, side by
side. Where no compiler is found or the build fails, observe=auto says why on one stderr line and falls back to
the XLA path (the observations are the same bits either way); observe=kernel is then an error.
"""

from __future__ import annotations

import contextlib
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
PACK_BF16, PACKED_PRODUCT = "zson_pack_bf16", "zson_packed_product"
PANEL = 32  # output columns per packed panel (csrc/product.cc)
FLAGS = ["-O3", "-std=c++17", "-shared", "-fPIC", "-w"]  # no -march: the cache may be shared between hosts
# the attention's reductions vectorized (omp simd, no OpenMP runtime), its products fused, for this host's vector
# units (its library is keyed by the CPU's feature flags too, so another host builds its own)
ATTEND_FLAGS = ["-fopenmp-simd", "-ffp-contract=fast", "-march=native", "-mprefer-vector-width=512"]


def _build_many(sources: list[tuple[Path, tuple[str, ...]]]) -> list[Path | RuntimeError]:
    """The library of each (source, extra flags), or the error that stopped its build. Those not yet in the
    cache are compiled side by side (one compiler process each) under one lock, so that processes starting
    together (test workers, a run's processes) compile each library once and the others wait for it."""
    import fcntl

    import jaxlib

    cxx = os.environ.get("CXX", "c++")
    if shutil.which(cxx) is None:
        return [RuntimeError(f"no C++ compiler ({cxx!r} not found; set CXX)")] * len(sources)
    jobs = []
    for src, extra in sources:
        flags = FLAGS + list(extra)
        key = hashlib.sha256(src.read_bytes() + jaxlib.__version__.encode() + " ".join([cxx] + flags).encode()
                             + (cpu_flags().encode() if "-march=native" in flags else b""))
        jobs.append((src, flags, cache_dir() / f"{src.stem}-{key.hexdigest()[:16]}.so"))
    out: list[Path | RuntimeError] = [lib for _, _, lib in jobs]
    if all(lib.exists() for lib in out):
        return out
    cache_dir().mkdir(parents=True, exist_ok=True)
    with open(cache_dir() / "kernels.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        started = []
        try:
            for i, (src, flags, lib) in enumerate(jobs):
                if lib.exists():
                    continue
                fd, tmp = tempfile.mkstemp(suffix=".so", dir=lib.parent)  # built beside, then renamed: no torn file
                os.close(fd)
                cmd = [cxx, *flags, f"-I{jax.ffi.include_dir()}", str(src), "-o", tmp]
                try:
                    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
                except OSError:
                    os.unlink(tmp)  # the compiler would not start: no library file left half made
                    raise
                started.append((i, tmp, proc))
            for i, tmp, proc in started:
                _, err = proc.communicate()
                if proc.returncode != 0:
                    last = (err.strip().splitlines() or ["?"])[-1]
                    out[i] = RuntimeError(f"{cxx} failed on {jobs[i][0].name}: {last}")
                else:
                    os.replace(tmp, jobs[i][2])
        finally:
            for _, tmp, proc in started:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
                if os.path.exists(tmp):
                    os.unlink(tmp)
    return out


@lru_cache(maxsize=None)
def _libraries() -> dict[str, Path | RuntimeError]:
    """Both kernels' libraries, built together at the first use of either: a run that takes one takes the other
    a moment later, and two compilers side by side take the time of the longer (the attention's)."""
    names = {"observe": (), "attend": tuple(ATTEND_FLAGS), "product": tuple(ATTEND_FLAGS)}
    with contextlib.ExitStack() as stack:
        srcs = [Path(stack.enter_context(resources.as_file(resources.files("zson_jax") / "csrc" / f"{n}.cc")))
                for n in names]
        return dict(zip(names, _build_many(list(zip(srcs, names.values())))))


def _library(name: str) -> Path:
    lib = _libraries()[name]
    if isinstance(lib, RuntimeError):
        raise lib
    return lib


@lru_cache(maxsize=None)
def unavailable_reason() -> str | None:
    """None once the observation kernel is built and registered (the first call builds it), else why not."""
    try:
        lib = ctypes.CDLL(str(_library("observe")))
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
    return _register("attend", {ATTEND_FORWARD: "ZsonAttendForward", ATTEND_BACKWARD: "ZsonAttendBackward",
                                ATTEND_BACKWARD_WEIGHTS: "ZsonAttendBackwardWeights"})


@lru_cache(maxsize=None)
def product_unavailable_reason() -> str | None:
    """None once the packed product's kernels are built and registered (the first call builds them), else why not."""
    return _register("product", {PACK_BF16: "ZsonPackBf16", PACKED_PRODUCT: "ZsonPackedProduct"})


def _register(library: str, targets: dict[str, str]) -> str | None:
    """Each FFI target (name -> the library's handler symbol) of a kernel library registered: None, or why not."""
    try:
        lib = ctypes.CDLL(str(_library(library)))
        for name, symbol in targets.items():
            jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
    except (OSError, RuntimeError, AttributeError) as e:
        return str(e)
    return None


def pack_bf16(w):
    """A float32 kernel (..., K, N), N a multiple of 32, as the packed product reads it, bfloat16 bits
    (..., N / 32, ceil(K / 2), 32, 2), and w in bfloat16 (..., K, N), both rounded to nearest even as XLA's
    convert rounds: one pass over w for both."""
    _ready(product_unavailable_reason, "packed product")
    k, n = w.shape[-2:]
    if n % PANEL:
        raise ValueError(f"packed product: {n} columns, not a multiple of {PANEL}")
    out = (jax.ShapeDtypeStruct(w.shape[:-2] + (n // PANEL, (k + 1) // 2, PANEL, 2), jnp.uint16),
           jax.ShapeDtypeStruct(w.shape, jnp.bfloat16))
    return jax.ffi.ffi_call(PACK_BF16, out, vmap_method="broadcast_all")(w.astype(jnp.float32))


def packed_product(x, packed):
    """x (..., M, K) float32 times the kernel that `pack_bf16` packed: x rounded to bfloat16, float32 sums, (..., M, N).
    The leading axes of `packed` are those of x's first (a vmapped sweep's members)."""
    _ready(product_unavailable_reason, "packed product")
    n = packed.shape[-4] * PANEL
    out = jax.ShapeDtypeStruct(x.shape[:-1] + (n,), jnp.float32)
    return jax.ffi.ffi_call(PACKED_PRODUCT, out, vmap_method="broadcast_all")(x.astype(jnp.float32), packed)


def _ready(reason_of, what: str) -> None:
    reason = reason_of()
    if reason:
        raise RuntimeError(f"{what} unavailable: {reason}")


ATTEND_WIDTHS = (5, 8)  # the kernel's unrolled feature sizes (SSNet's 5; each one more costs its build seconds)


def _pad_width(x) -> int:
    """Zero features to put in front of x's last axis so that the kernel runs it at one of its widths: 0 for
    SSNet's 5 and for 8, else up to 8. In front, so that the last feature stays last (the out-of-view keys'
    scalar path reads it); the zeros add exact zeros to every product, and the outputs' pads are sliced off."""
    d = x.shape[-1]
    if not 1 <= d <= ATTEND_WIDTHS[-1]:
        raise ValueError(f"attention kernel: feature size {d} outside 1..{ATTEND_WIDTHS[-1]}")
    return 0 if d in ATTEND_WIDTHS else ATTEND_WIDTHS[-1] - d


def _pad_front(a, k: int, axes: int = 1):
    """a with k zeros in front of each of its last `axes` axes."""
    return a if k == 0 else jnp.pad(a, [(0, 0)] * (a.ndim - axes) + [(k, 0)] * axes)


def attend_forward(x, w):
    """softmax(q k^T) v with q, k, v = x w[..., 0], x w[..., 1], x w[..., 2] over (..., n, d) float32 inputs
    (every leading axis a batch of independent environments) and (..., 3, d, d) weights (leading axes: those
    of x's first, each weight set for an equal share of the environments), and each row's log-sum-exp of its
    scores, (..., n), from which attend_backward recomputes the weights."""
    _ready(attend_unavailable_reason, "attention kernel")
    k = _pad_width(x)
    x, w = _pad_front(x, k), _pad_front(w, k, 2)
    out = (jax.ShapeDtypeStruct(x.shape, jnp.float32), jax.ShapeDtypeStruct(x.shape[:-1], jnp.float32))
    call = jax.ffi.ffi_call(ATTEND_FORWARD, out, vmap_method="broadcast_all")
    y, lse = call(x, w)
    return y[..., k:], lse


def attend_backward(x, w, y, lse, dy):
    """(dx, dw) of attend_forward at (x, w), whose outputs were (y, lse), for the output cotangent dy; dw
    summed over each weight set's environments in their order (the same bits for any thread schedule)."""
    _ready(attend_unavailable_reason, "attention kernel")
    k = _pad_width(x)
    x, w, y, dy = _pad_front(x, k), _pad_front(w, k, 2), _pad_front(y, k), _pad_front(dy, k)
    call = jax.ffi.ffi_call(ATTEND_BACKWARD, (jax.ShapeDtypeStruct(x.shape, jnp.float32),
                                              jax.ShapeDtypeStruct(w.shape, jnp.float32)),
                            vmap_method="broadcast_all")
    dx, dw = call(x, w, y, lse, dy)
    return dx[..., k:], dw[..., k:, k:]


def attend_backward_weights(x, w, y, lse, dy):
    """dw alone, as attend_backward's, for an input that takes no gradient (SSNet's observations): the keys out of
    view (inputs 0 but the last) then run as scalars per row, four products per pair where a general key takes 25."""
    _ready(attend_unavailable_reason, "attention kernel")
    k = _pad_width(x)
    x, w, y, dy = _pad_front(x, k), _pad_front(w, k, 2), _pad_front(y, k), _pad_front(dy, k)
    call = jax.ffi.ffi_call(ATTEND_BACKWARD_WEIGHTS, jax.ShapeDtypeStruct(w.shape, jnp.float32),
                            vmap_method="broadcast_all")
    return call(x, w, y, lse, dy)[..., k:, k:]
