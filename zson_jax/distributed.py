"""Training across processes with JAX's multi-controller runtime (`jax.distributed`): every process runs the
same program on its share of the environments; gradients are all-reduced across all devices of all
processes (on the CPU over gloo); process 0 alone writes the run's files.

`train coordinator=HOST:PORT num_processes=N process_id=I` (or the environment: ZSON_COORDINATOR,
ZSON_NUM_PROCESSES, ZSON_PROCESS_ID; under SLURM with several tasks and no coordinator given, JAX's own
cluster detection). A process that cannot reach the coordinator within INIT_TIMEOUT seconds, a mismatch of
settings between processes, or a process that stops mid-run (the others see no progress for `peer_timeout`
seconds) gives one error line and exit 2 in every surviving process.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import threading
import time

import numpy as np

from zson_jax.errors import UserError

INIT_TIMEOUT = int(os.environ.get("ZSON_INIT_TIMEOUT", "60"))  # seconds to wait for every process to join
KEYS = ("coordinator", "num_processes", "process_id")
JOINED = "joined the process group as process"  # the line that tells `supervise` the group has formed
ENV = {"coordinator": "ZSON_COORDINATOR", "num_processes": "ZSON_NUM_PROCESSES", "process_id": "ZSON_PROCESS_ID"}


def settings(argv: list[str]) -> dict:
    """The process-group keys from the command line, else the environment (before the config is parsed: JAX's
    backends must not start before `jax.distributed.initialize`)."""
    given = dict(a.split("=", 1) for a in argv if "=" in a and a.split("=", 1)[0] in KEYS)
    out = {k: given.get(k, os.environ.get(ENV[k], "")) for k in KEYS}
    try:
        n = int(out["num_processes"] or 1)
        i = int(out["process_id"] or 0)
    except ValueError:
        raise UserError(f"num_processes={out['num_processes']!r} / process_id={out['process_id']!r}: expected "
                        f"integers")
    return {"coordinator": out["coordinator"], "num_processes": n, "process_id": i}


def supervise(module: str, argv: list[str]) -> int | None:
    """A process of a group runs the command in a child and watches it: XLA's distributed runtime ends a process
    whose peers or coordinator went away with an abort and pages of C++ log, which becomes one error line here
    (the log is kept in a file the line names). None when this is the child or a single process."""
    import re
    import signal
    import subprocess
    import tempfile

    s = settings(argv)
    if os.environ.get("ZSON_SUPERVISED") or (s["num_processes"] == 1 and not s["coordinator"]):
        return None
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the child (same process group): it checkpoints
    log = tempfile.NamedTemporaryFile("w", prefix=f"zson_jax_process{s['process_id']}_", suffix=".log",
                                      delete=False)
    child = subprocess.Popen([sys.executable, "-m", module, *argv], stderr=subprocess.PIPE, text=True,
                             env=dict(os.environ, ZSON_SUPERVISED="1"), preexec_fn=_die_with_parent)
    runtime = re.compile(r"^([EFWI]\d{4} |\*\*\* |\s+@ |RPC: |Barrier result|\[Gloo\])")
    fatal, last, joined = None, "", False
    for line in child.stderr:
        if line.startswith(JOINED):  # the child's handshake line, not for the user
            joined = True
            continue
        log.write(line)
        if runtime.match(line) or (fatal and not line.strip()):
            if line.startswith("F") and fatal is None:
                fatal = line.split("] ", 1)[-1].strip()
            continue
        last = line
        sys.stderr.write(line)
        sys.stderr.flush()
    rc = child.wait()
    log.close()
    if rc >= 0 and rc != 134:
        os.unlink(log.name)
        return rc
    if not joined:
        print(f"error: process {s['process_id']}: could not join the {s['num_processes']} processes at "
              f"{s['coordinator'] or 'the SLURM coordinator'} within {INIT_TIMEOUT} s (is every process started, "
              f"and process 0 reachable there?); log: {log.name}", file=sys.stderr)
        return 2
    why = (fatal or last.strip() or f"signal {-rc}")[:160]
    print(f"error: process {s['process_id']}: the distributed runtime stopped it, another process of the run "
          f"stopped ({why}); log: {log.name}", file=sys.stderr)
    return 2


def _die_with_parent():
    """In the child, before exec: the kernel kills it when the supervising process dies (Linux prctl), so that
    a killed process of the group takes its worker with it."""
    import ctypes
    import signal

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass  # not Linux: a killed supervisor leaves its worker to the peer timeout


def initialize(argv: list[str], timeout: int = INIT_TIMEOUT) -> bool:
    """Join the process group the arguments (or the environment) describe; False for a single process."""
    s = settings(argv)
    slurm = int(os.environ.get("SLURM_NTASKS", "1") or 1) > 1 and not s["coordinator"] and s["num_processes"] == 1
    if s["num_processes"] == 1 and not slurm:
        return False
    if not slurm:
        if s["num_processes"] < 1 or not 0 <= s["process_id"] < s["num_processes"]:
            raise UserError(f"process_id={s['process_id']} is not in 0..{s['num_processes'] - 1}")
        if not s["coordinator"] or ":" not in s["coordinator"]:
            raise UserError(f"num_processes={s['num_processes']} needs coordinator=HOST:PORT (process 0's address)")
    import jax

    import zson_jax.errors as errors

    errors.HARD_EXIT = True  # an error ends the process at once: the runtime's shutdown would wait for dead peers
    _keep_stdout_for_results()
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        if slurm:
            jax.distributed.initialize(initialization_timeout=timeout)
        else:
            jax.distributed.initialize(coordinator_address=s["coordinator"], num_processes=s["num_processes"],
                                       process_id=s["process_id"], initialization_timeout=timeout)
    except Exception as e:  # noqa: BLE001 - XLA raises several types for a coordinator that does not answer
        first = (str(e).strip().splitlines() or [type(e).__name__])[0][:160]
        raise UserError(f"process {s['process_id']}: could not join the {s['num_processes']} processes at "
                        f"{s['coordinator'] or 'the SLURM coordinator'} within {timeout} s ({first})")
    print(f"{JOINED} {jax.process_index()} of {jax.process_count()}", file=sys.stderr)
    return True


def _keep_stdout_for_results():
    """Gloo prints its connection lines on file descriptor 1: send that descriptor to stderr and keep Python's
    stdout (the results table) on a copy of the original."""
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    sys.stdout = os.fdopen(saved, "w", buffering=1)


def is_main() -> bool:
    import jax

    return jax.process_index() == 0


def process_count() -> int:
    import jax

    return jax.process_count()


def host(tree):
    """Numpy values of a tree whose arrays are replicated (metrics, parameters): each process's own copy."""
    import jax

    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            x = x.addressable_data(0)
        return np.asarray(x)

    return jax.tree.map(one, tree)


def check_same(config: dict):
    """Every process must run the same settings: UserError in every process if they differ."""
    from jax.experimental import multihost_utils

    text = json.dumps({k: v for k, v in config.items() if k not in KEYS + ("out_dir",)}, sort_keys=True)
    digest = np.frombuffer(hashlib.sha256(text.encode()).digest()[:8], np.uint32)
    every = np.asarray(multihost_utils.process_allgather(digest)).reshape(-1, 2)
    differ = [i for i in range(len(every)) if not np.array_equal(every[i], every[0])]
    if differ:
        raise UserError(f"the processes were given different settings (process {differ[0]} differs from "
                        f"process 0): start every process with the same keys, out_dir included")


def barrier(name: str):
    from jax.experimental import multihost_utils

    try:
        multihost_utils.sync_global_devices(name)
    except Exception as e:  # noqa: BLE001 - a peer that went away fails the barrier's all-gather
        if not is_peer_failure(e):
            raise
        raise peer_failed(e) from None


class Watchdog:
    """A process of the group that stops leaves the others blocked in a collective: a thread that ends this
    process with one error line when no step made progress for `timeout` seconds. The clock starts at the first
    beat (the training loop's start): the compiles and the restore before it take longer than a step, the more
    so on a loaded machine, and a peer lost there fails its collectives with an error of their own."""

    def __init__(self, timeout: float):
        import jax

        self.timeout, self.last, self.stopped = timeout, None, False
        self.index = jax.process_index()
        threading.Thread(target=self._watch, daemon=True).start()

    def beat(self):
        self.last = time.monotonic()

    def stop(self):
        self.stopped = True

    def _watch(self):
        while not self.stopped:
            time.sleep(min(1.0, self.timeout / 10))
            if not self.stopped and self.last is not None and time.monotonic() - self.last > self.timeout:
                print(f"error: process {self.index}: no progress for {self.timeout:.0f} s; another process of the "
                      f"run stopped or cannot be reached (peer_timeout)", file=sys.stderr)
                sys.stderr.flush()
                os._exit(2)


def is_peer_failure(e: Exception) -> bool:
    """An error of a collective whose peer went away: XLA's runtime error, or gloo's (orbax's checkpoint sync
    raises it as a ValueError)."""
    import jax

    text = str(e)
    return isinstance(e, jax.errors.JaxRuntimeError) or any(
        s in text for s in ("Gloo", "gloo", "Connection reset", "UNAVAILABLE", "DEADLINE_EXCEEDED"))


def peer_failed(e: Exception) -> UserError:
    """A collective that failed because another process went away, as the one error line."""
    import jax

    first = (str(e).strip().splitlines() or [type(e).__name__])[0][:160]
    return UserError(f"process {jax.process_index()}: another process of the run stopped ({first})")
