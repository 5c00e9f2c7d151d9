"""Hand-written CPU kernels, built on first use and called through XLA's FFI.

One for now: the SSNet observation (csrc/observe.cc; env.observe explains the layout and keeps the XLA
path, which GPUs and sharded runs use). The source is compiled once per machine with the system's C++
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

OBSERVE_TARGET = "zson_observe"
FLAGS = ["-O3", "-std=c++17", "-shared", "-fPIC", "-w"]  # no -march: the cache may be shared between hosts


def _build(src: Path) -> Path:
    import jaxlib

    cxx = os.environ.get("CXX", "c++")
    if shutil.which(cxx) is None:
        raise RuntimeError(f"no C++ compiler ({cxx!r} not found; set CXX)")
    key = hashlib.sha256(src.read_bytes() + jaxlib.__version__.encode() + " ".join([cxx] + FLAGS).encode())
    lib = cache_dir() / f"{src.stem}-{key.hexdigest()[:16]}.so"
    if lib.exists():
        return lib
    lib.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=lib.parent)  # build beside, then rename: no torn file
    os.close(fd)
    try:
        cmd = [cxx, *FLAGS, f"-I{jax.ffi.include_dir()}", str(src), "-o", tmp]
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
def warn_unavailable(reason: str) -> None:
    """One stderr line per process when observe=auto falls back to the XLA path."""
    print(f"zson_jax: observation kernel unavailable ({reason}); using the XLA path, same results",
          file=sys.stderr)


def observe(pose, target, det_offset, det_row, det_feat, obs_template):
    """(num_rows, 5) observation of one pose (vmap it; the batch reaches the kernel whole). The tables must
    not be vmapped over, and pose and target batched alike or one of them not at all (else the kernel says
    to use observe=xla)."""
    reason = unavailable_reason()  # builds and registers it, if this is the first use
    if reason:
        raise RuntimeError(f"observation kernel unavailable: {reason}")
    n = obs_template.shape[-2]
    shape = jnp.broadcast_shapes(pose.shape, target.shape) + (n, 5)
    call = jax.ffi.ffi_call(OBSERVE_TARGET, jax.ShapeDtypeStruct(shape, jnp.float32), vmap_method="expand_dims")
    return call(pose.astype(jnp.int32), target.astype(jnp.int32), det_offset, det_row, det_feat, obs_template)
