import atexit
import os
import shutil
import tempfile

import numpy as np
import pytest

# One persistent XLA compilation cache for the session, shared with the command lines the tests start: many
# tests compile the same tiny programs (same HLO, same executable), so each is compiled once per test run.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="zson_jax_test_xla_cache_")
    atexit.register(shutil.rmtree, os.environ["JAX_COMPILATION_CACHE_DIR"], True)
# every program, however quick to compile (jax caches only those over 1 s by default): the tests' evaluators and
# small helpers recur in dozens of runs
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

from zson_jax.ithor import RawScene, SceneObject


def pytest_configure(config):
    config.addinivalue_line("markers", "heavy(seconds): a long test (rough seconds on 2 cores), scheduled first")


def pytest_collection_modifyitems(config, items):
    """Longest first: with two xdist workers the long tests overlap each other instead of one of them ending the
    run alone on one core while the other idles (docs/performance.md, "The test suite")."""
    def weight(item):
        m = item.get_closest_marker("heavy")
        return -m.args[0] if m else 0

    items.sort(key=weight)


def randn(seed, shape):
    """Standard normal float32 test data from numpy, put on the device as it is: no threefry program (nor, with
    device_put, a conversion program) to compile per shape, as jax.random.normal and jnp.asarray have."""
    import jax

    return jax.device_put(np.random.default_rng(seed).standard_normal(shape, dtype=np.float32))


def obj(oid, otype, lo, hi, openable=False, is_open=False, parents=()):
    lo, hi = np.array(lo, float), np.array(hi, float)
    c = (lo + hi) / 2
    return SceneObject(oid, otype, c, hi - lo, openable, is_open, tuple(parents), c.copy())


def make_scene(objects, points, name="FloorPlan1"):
    """A hand-made scene: a 10 m floor, the given objects and reachable (x, z) points."""
    pts = np.array(points, float)
    return RawScene(name, list(objects), np.array([-5.0, -0.1, -5.0]), np.array([5.0, 0.0, 5.0]), pts, None)


@pytest.fixture(scope="session")
def bank():
    """The real 120-scene bank (compiled once per machine into the cache)."""
    from zson_jax.scenes import load_bank

    return load_bank()
