"""The training loop over run directories: one run (`python -m zson_jax.train`), or a group of sweep members
that differ only in traced settings, vmapped in one compiled program (`python -m zson_jax.sweep`).

Each member keeps the files of a single run in its own directory (config.json, versions.json, metrics.jsonl,
timing.jsonl, checkpoints/, episodes.json, eval.json, eval_random.json). The members of a group advance in
lockstep, one compiled call of `updates_per_call` updates at a time; a member that has reached its
total_episodes (or failed with a NaN) keeps its state while the others go on, so that it stops after the
same number of updates as it would alone. Each member checkpoints and resumes on its own schedule.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import signal
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from zson_jax import distributed as D
from zson_jax import evaluation as EV
from zson_jax import learning as Lr
from zson_jax.config import TrainConfig
from zson_jax.errors import UserError
from zson_jax.run import Checkpoints, Experiment, atomic_write, hparams, sharded
from zson_jax.vocab import eval_scene_sets

HOST_KEYS = ("updates", "episodes", "env_steps")


def chunk_record(m: dict, host: dict) -> dict:
    """One metrics.jsonl line from a chunk's summed metrics (all values deterministic)."""
    u = float(m["updates"])
    ep = max(float(m["episodes"]), 1.0)
    return {"update": int(host["updates"]), "episodes": int(host["episodes"]), "env_steps": int(host["env_steps"]),
            "train_SR": round(100 * float(m["successes"]) / ep, 4), "train_SPL": round(100 * float(m["spl"]) / ep, 4),
            "train_ep_len": round(float(m["length"]) / ep, 4),
            "reward_per_step": round(float(m["reward"]) / float(m["steps"]), 6),
            **{k: round(float(m[k]) / u, 6) for k in ("loss", "policy_loss", "value_loss", "entropy", "grad_norm")}}


def available_memory() -> int:
    """Bytes this process may still allocate: MemAvailable of /proc/meminfo (Linux), else the physical memory."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    import os

    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


@dataclasses.dataclass
class Program:
    """A group's compiled update call and what it needs (built before anything is allocated or written)."""

    ex: Experiment
    cfgs: list[TrainConfig]
    vmapped: bool
    keys: jax.Array
    hp: Lr.HParams
    init: object
    chunk: object  # the compiled `chunk`
    memory_bytes: int  # XLA's count of the call's arguments, results and temporaries
    compile_s: float


# The programs this process has compiled, by everything that fixes an executable (the static config, vmapped and
# the member count, the layout, the arguments' shapes): a later run of the same program in the process (a test
# suite's runs, an evaluation sweep) skips the trace, the lowering and the compile. The latest few are kept.
_PROGRAMS: dict = {}
PROGRAMS_KEPT = 4


def _avals(*trees):
    return tuple((jax.tree.structure(t), tuple((tuple(np.shape(x)), str(x.dtype)) for x in jax.tree.leaves(t)))
                 for t in trees)


def member_hparams(hps: list[Lr.HParams]):
    """The members' traced settings for their vmapped program and its in_axes: stacked (axis 0) where they
    differ, one unbatched value where all members share it. A branch on a shared setting (the row shuffle on
    shuffle_rows) then stays a branch: on a batched predicate vmap makes it a select of both sides that first
    copies every operand, the scene tables included, once per member."""
    def same(*x):
        return all(np.array_equal(np.asarray(x[0]), np.asarray(y)) for y in x[1:])

    hp = jax.tree.map(lambda *x: jnp.asarray(x[0]) if same(*x) else jnp.stack(x), *hps)
    axes = jax.tree.map(lambda *x: None if same(*x) else 0, *hps)
    return hp, axes


def compile_program(cfgs: list[TrainConfig], vmapped: bool, ex: Experiment | None = None, what: str = "") -> Program:
    """Build the experiment and compile its update call from the shapes alone (`jax.eval_shape`), so that the
    memory it needs is known before a byte of the runner exists. With `what` (the program's name in the error
    line), a training state that alone exceeds the available memory is refused before the compile."""
    vocab = any(c.vocab_targets > 0 for c in cfgs)
    ex = ex or Experiment(cfgs[0], vocab_episodes=vocab)
    if vocab and not ex.env_params.vocab_episodes:
        raise ValueError("a member draws vocabulary targets, but the program's env_params leave their code out")
    if vmapped:
        keys = jnp.stack([jax.random.PRNGKey(c.seed) for c in cfgs])
        hp, hp_axes = member_hparams([hparams(c) for c in cfgs])
    else:
        keys, hp, hp_axes = jax.random.PRNGKey(cfgs[0].seed), ex.hp, None
    # ex.init and ex.chunk are functions of ex.static alone (the scene arrays are arguments); the avals of hp
    # tell which settings are batched
    key = (ex.static, vmapped, len(cfgs), ex.cfg.devices, ex.cfg.num_processes,  # the two fix sharded(cfg)
           _avals(keys, hp, ex.env_params))
    init, compiled, need = _PROGRAMS.pop(key, (None, None, 0))
    if init is None:
        init = jax.jit(jax.vmap(ex.init, in_axes=(0, hp_axes, None))) if vmapped else jax.jit(ex.init)
    shapes = jax.eval_shape(init, keys, hp, ex.env_params)
    if what and not sharded(ex.cfg):  # hopeless sizes fail in a second rather than after the compile
        check_memory(sum(s.size * s.dtype.itemsize for s in jax.tree.leaves(shapes)), what, "its training state alone")
    t0 = time.perf_counter()
    if compiled is None:
        chunk = jax.jit(jax.vmap(ex.chunk, in_axes=(0, hp_axes, None))) if vmapped else jax.jit(ex.chunk)
        if sharded(ex.cfg):  # compiled for the sharded layout the run will use
            shardings = Lr.runner_shardings(shapes, Lr.data_mesh(ex.cfg.devices or None))
            shapes = jax.tree.map(lambda s, sh: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sh), shapes, shardings)
        compiled = chunk.lower(shapes, hp, ex.env_params).compile()
        mem = compiled.memory_analysis()
        need = int(mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes
                   - mem.alias_size_in_bytes) if mem is not None else 0
    _PROGRAMS[key] = (init, compiled, need)
    while len(_PROGRAMS) > PROGRAMS_KEPT:
        _PROGRAMS.pop(next(iter(_PROGRAMS)))
    return Program(ex, list(cfgs), vmapped, keys, hp, init, compiled, need, time.perf_counter() - t0)


def check_memory(need: int, what: str, counted: str = "XLA's count of the training call"):
    have = available_memory()
    if need > have:
        raise UserError(f"{what} needs about {need / 2**30:.1f} GiB ({counted}), more than "
                        f"the {have / 2**30:.1f} GiB available; lower num_envs or rollout_steps")


class Member:
    """The host side of one run directory: counters, files, checkpoints."""

    def __init__(self, cfg: TrainConfig, out: Path):
        self.cfg, self.out = cfg, out
        self.ckpt = Checkpoints(out / "checkpoints")
        self.metrics_path = out / "metrics.jsonl"
        self.host = {k: 0 for k in HOST_KEYS}
        self.failed = None  # the error line of a NaN
        self.next_eval = math.inf  # training episodes at which the next evaluation during training is due
        self.last_ckpt = 0  # the update of the last checkpoint

    @property
    def active(self) -> bool:
        return self.failed is None and self.host["episodes"] < self.cfg.total_episodes

    def truncate_metrics(self):
        """The log cut back to the checkpoint's update: lines past it go, and so does a line that is not whole JSON
        (the torn last line of a killed process or a full disk), as the checkpoint, not the log, says where the run is."""
        lines = self.metrics_path.read_text().splitlines() if self.metrics_path.exists() else []
        kept = [ln for ln in lines if (rec := _record(ln)) is not None and rec["update"] <= self.host["updates"]]
        atomic_write(self.metrics_path, "".join(ln + "\n" for ln in kept))  # drop lines past the checkpoint


def _record(line: str):
    """A metrics.jsonl line as its dict; None for a blank or torn one."""
    try:
        rec = json.loads(line)
    except ValueError:
        return None
    return rec if isinstance(rec, dict) and isinstance(rec.get("update"), int) else None


def _take(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


@jax.jit
def _member(runner, i):
    """Member i of a vmapped runner: one compiled call (per-leaf indexing outside jit is one dispatch per leaf)."""
    return _take(runner, i)


@jax.jit
def _stack(trees):
    """Members' states as one vmapped runner: one compiled call, not one stacking dispatch per leaf."""
    return jax.tree.map(lambda *x: jnp.stack(x), *trees)


def progress_bar(total: int, initial: int = 0):
    """tqdm on a terminal; elsewhere (nohup, a batch job's log) a plain line every LogProgress.EVERY seconds."""
    if sys.stderr.isatty():
        from tqdm import tqdm

        return tqdm(total=total, initial=initial, unit="ep", dynamic_ncols=True)
    return LogProgress(total, initial)


class LogProgress:
    """The progress bar's figures as a line per interval (tqdm's subset that the loops use): episodes done,
    the postfix (env steps/s), elapsed time and the time left at the last interval's rate."""

    EVERY = 60.0

    def __init__(self, total: int, initial: int = 0):
        self.total, self.n, self.postfix = total, initial, ""
        self.t0 = self.t_last = time.perf_counter()
        self.n_last = initial
        self.started = False

    def update(self, k: int):
        self.n += k
        if not self.started:  # the first update may be what resumed members had done: not this run's rate
            self.started, self.n_last, self.t_last = True, self.n, time.perf_counter()
            return
        now = time.perf_counter()
        if now - self.t_last >= self.EVERY:
            self._line(now)

    def set_postfix(self, refresh=False, **kw):
        self.postfix = ", ".join(f"{k} {v}" for k, v in kw.items())

    def close(self):
        if self.n != self.n_last:
            self._line(time.perf_counter())

    def _line(self, now: float):
        rate = (self.n - self.n_last) / max(now - self.t_last, 1e-9)
        left = f", about {_hms((self.total - self.n) / rate)} left" if rate > 0 and self.n < self.total else ""
        post = f", {self.postfix}" if self.postfix else ""
        print(f"progress: {self.n:,} / {self.total:,} episodes ({100 * self.n / max(self.total, 1):.1f}%){post}, "
              f"{_hms(now - self.t0)} elapsed{left}", file=sys.stderr, flush=True)
        self.n_last, self.t_last = self.n, now


def _hms(seconds: float) -> str:
    s = int(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def _finite(m, params, vmapped):
    """Per member: the chunk's loss and gradient norm and all parameters finite."""
    ok = np.isfinite(np.asarray(m["loss"])) & np.isfinite(np.asarray(m["grad_norm"]))
    return np.atleast_1d(ok & np.asarray(_params_finite(params, vmapped)))


@functools.partial(jax.jit, static_argnums=1)
def _params_finite(params, vmapped):
    axes = (lambda x: tuple(range(1, x.ndim))) if vmapped else (lambda x: None)
    return functools.reduce(jnp.logical_and, [jnp.all(jnp.isfinite(x), axis=axes(x)) for x in jax.tree.leaves(params)])


@jax.jit
def _keep(active, new, old):
    """Per member (leading axis), the new state where it is still training, else its old one."""
    return jax.tree.map(lambda a, b: jnp.where(active.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), new, old)


def train(prog: Program, outs: list[Path], bar=None) -> dict:
    """Train the program's members into `outs` (directories already prepared), evaluate them, write their files.
    `bar`: a progress bar shared with other programs (a sweep), else one of its own. Returns {"interrupted",
    "members" (their Member: counters, `failed`), and unless interrupted "results" (eval dict per member, None
    for a failed one) and "random" (uniform actions on the same episodes)}."""
    ex, vmapped = prog.ex, prog.vmapped
    main = D.is_main()  # of several processes, process 0 alone writes files and evaluates (distributed.py)
    watchdog = D.Watchdog(ex.cfg.peer_timeout) if D.process_count() > 1 else None
    members = [Member(c, o) for c, o in zip(prog.cfgs, outs)]
    runner = prog.init(prog.keys, prog.hp, ex.env_params)
    if sharded(ex.cfg):  # data parallelism over a `data` mesh axis (see learning.shard_runner)
        runner = Lr.shard_runner(D.host(runner), Lr.data_mesh(ex.cfg.devices or None))
    runner = _resume(members, runner, vmapped, ex)
    # eval_scenes is shared by a program's members (not swept); val+test evaluates on both, each to its own files
    sets = tuple(sorted(eval_scene_sets(ex.cfg.eval_scenes), key=lambda s: s == "test"))  # test last
    episodes = {s: ex.episodes(scenes=s) for s in sets}
    if main:
        for mb in members:
            for s in sets:
                EV.save_episodes(mb.out / f"episodes{EV.scenes_tag(s)}.json", episodes[s])

    def progress():
        return sum(min(mb.host["episodes"], mb.cfg.total_episodes) for mb in members)

    own_bar = bar is None
    if own_bar:
        bar = progress_bar(sum(mb.cfg.total_episodes for mb in members), initial=progress())
    else:
        bar.update(progress())  # what the resumed members had done
    seen = progress()
    for mb in members:
        ev = mb.cfg.eval_every
        mb.next_eval = (mb.host["episodes"] // ev + 1) * ev if ev else math.inf
        mb.last_ckpt = mb.host["updates"]
    interrupted = False

    def on_sigint(*_):
        nonlocal interrupted
        interrupted = True

    old_handler = signal.signal(signal.SIGINT, on_sigint)
    files = [(open(mb.metrics_path, "a"), open(mb.out / "timing.jsonl", "a")) if main else (None, None)
             for mb in members]
    if watchdog:
        watchdog.beat()  # its clock starts with the training steps
    try:
        while any(mb.active for mb in members) and not interrupted:
            active = np.array([mb.active for mb in members])
            t = time.perf_counter()
            new_runner, m = prog.chunk(runner, prog.hp, ex.env_params)
            m = D.host(m)
            dt = time.perf_counter() - t
            if watchdog:
                watchdog.beat()
            ok = _finite(m, D.host(new_runner.params) if watchdog else new_runner.params, vmapped)
            for i, mb in enumerate(members):
                if not active[i]:
                    continue
                mi = _take(m, i) if vmapped else m
                if not ok[i]:
                    if mb.ckpt.latest() is None:
                        mb.ckpt.save(mb.host["updates"], _member(runner, i) if vmapped else runner, mb.host)
                    mb.failed = (f"NaN or inf in training at update {mb.host['updates'] + 1}.."
                                 f"{mb.host['updates'] + int(mi['updates'])}; stopped, the last good checkpoint "
                                 f"({mb.ckpt.latest()}) is kept")
                    if not vmapped:
                        raise UserError(mb.failed)
                    print(f"{mb.out}: {mb.failed}", file=sys.stderr)
                    active[i] = False
            if vmapped:
                runner = _keep(jnp.asarray(active), new_runner, runner)
            else:
                runner = new_runner
            for i, mb in enumerate(members):
                if not active[i]:
                    continue
                mi = _take(m, i) if vmapped else m
                mb.host = {"updates": mb.host["updates"] + int(mi["updates"]),
                           "episodes": mb.host["episodes"] + int(mi["episodes"]),
                           "env_steps": mb.host["env_steps"] + int(mi["steps"])}
                rec = chunk_record(mi, mb.host)
                state = None if vmapped else runner  # a member's slice only where it is evaluated or saved
                if mb.host["episodes"] >= mb.next_eval:
                    if main:
                        state = _member(runner, i) if state is None else state
                        for s in sets:
                            res = ex.evaluate(D.host(state.params), episodes[s], seed=mb.cfg.eval_seed)
                            rec["eval" + ("" if s == "test" else "_" + s)] = {
                                g: res[g]["L>=1"] if res[g] else None for g in EV.GROUPS}
                        if watchdog:
                            watchdog.beat()  # the evaluation was progress too
                    mb.next_eval += mb.cfg.eval_every
                mf, tf = files[i]
                if main:
                    mf.write(json.dumps(rec) + "\n")
                    mf.flush()
                    tf.write(json.dumps({"update": mb.host["updates"], "seconds": round(dt, 4),
                                         "env_sps": round(float(mi["steps"]) / dt, 1)}) + "\n")
                    tf.flush()
                # A member that has just finished checkpoints now, so that a resume knows it is done.
                if mb.host["updates"] - mb.last_ckpt >= mb.cfg.checkpoint_every or not mb.active:
                    mb.ckpt.save(mb.host["updates"], _member(runner, i) if state is None else state, mb.host)
                    mb.last_ckpt = mb.host["updates"]
            bar.update(progress() - seen)
            seen = progress()
            steps = float(np.sum(np.asarray(m["steps"])[active])) if vmapped else float(m["steps"])
            post = {"sps": f"{steps / dt:,.0f}"}
            if not vmapped:
                post.update(SR=f"{rec['train_SR']:.1f}%", len=f"{rec['train_ep_len']:.1f}")
            bar.set_postfix(refresh=False, **post)
        if own_bar:
            bar.close()
        for i, mb in enumerate(members):
            if mb.failed is None and mb.ckpt.latest() != mb.host["updates"]:
                mb.ckpt.save(mb.host["updates"], _member(runner, i) if vmapped else runner, mb.host)
    except Exception as e:  # of several processes: a peer went away mid-collective (an update, a checkpoint's sync)
        if watchdog is None or isinstance(e, UserError) or not D.is_peer_failure(e):
            raise
        watchdog.stop()
        raise D.peer_failed(e) from None
    finally:
        signal.signal(signal.SIGINT, old_handler)
        for mf, tf in files:
            if mf is not None:
                mf.close()
                tf.close()
    if interrupted:
        if watchdog:
            watchdog.stop()
        return {"interrupted": True, "members": members}
    from zson_jax.errors import exit_on_sigint

    exit_on_sigint("interrupted during the final evaluation: the checkpoints are saved; rerun with resume=true "
                   "to evaluate")
    where = " and ".join("the 40 test scenes" if s == "test" else f"the {s} scenes" for s in sets)
    if not main:  # process 0 evaluates; the others wait for it, then end
        D.barrier("evaluated")
        watchdog.stop()
        return {"interrupted": False, "members": members, "results": [None] * len(members), "random": None}
    print(f"compile {prog.compile_s:.1f} s; evaluating on {where} ...", file=sys.stderr)
    for s in sets:  # the returned (printed) results are the last set's: test's where it is one of them
        tag = EV.scenes_tag(s)
        rnd = ex.evaluate({}, episodes[s], seed=ex.cfg.eval_seed, model="random")  # the same for every member
        results = []
        for i, mb in enumerate(members):
            if mb.failed:
                results.append(None)
                continue
            params = D.host((_member(runner, i) if vmapped else runner).params)
            res = ex.evaluate(params, episodes[s], seed=mb.cfg.eval_seed)
            atomic_write(mb.out / f"eval{tag}.json", json.dumps(res, indent=1))
            atomic_write(mb.out / f"eval_random{tag}.json", json.dumps(rnd, indent=1))
            results.append(res)
    if watchdog:
        D.barrier("evaluated")
        watchdog.stop()
    return {"interrupted": False, "members": members, "results": results, "random": rnd}


def _resume(members: list[Member], runner, vmapped: bool, ex: Experiment):
    """Restore each member from its latest checkpoint (or start it afresh if it has none); drop its metrics
    past the restored update. A vmapped member's numbers depend on its own state alone, so members may resume
    from different update counts (a kill between two members' saves, or an extension of members that had
    finished at different counts) and still continue exactly as they would have."""
    host0 = {k: 0 for k in HOST_KEYS}
    states, steps = [], []
    for i, mb in enumerate(members):
        template = _member(runner, i) if vmapped else runner
        step, state = None, template
        if mb.cfg.resume and mb.ckpt.latest() is not None:
            step, state, mb.host = mb.ckpt.restore(template, host0, fallback=True)
        states.append(state)
        steps.append(step)
    for i, mb in enumerate(members):
        if steps[i] is not None and D.is_main():
            mb.truncate_metrics()
            where = f" in {mb.out}" if len(members) > 1 else ""
            print(f"resumed from checkpoint {steps[i]} ({mb.host['episodes']} episodes){where}", file=sys.stderr)
        elif mb.metrics_path.exists() and D.is_main():
            mb.metrics_path.unlink()
    if all(s is None for s in steps):
        return runner
    runner = _stack(states) if vmapped else states[0]
    if sharded(ex.cfg):
        runner = Lr.shard_runner(runner, Lr.data_mesh(ex.cfg.devices or None))
    return runner
