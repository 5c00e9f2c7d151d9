"""Runs: what a config builds (`Experiment`), run directories and their guards, checkpoints, versions."""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import functools
import hashlib
import json
import os
import platform
import shutil
import sys
from importlib import metadata
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from zson_jax import env as E
from zson_jax import evaluation as EV
from zson_jax import learning as Lr
from zson_jax import models
from zson_jax.config import RUN_INDEPENDENT, TrainConfig, from_saved, stop_loss_on, to_dict
from zson_jax.errors import UserError
from zson_jax.ithor import package_path
from zson_jax.scenes import load_bank
from zson_jax.timing import cpu_info, preferred_matmul_dtype
from zson_jax.vocab import eval_scene_sets, parse_split


def static_config(cfg: TrainConfig, env_cfg: E.EnvConfig) -> Lr.StaticConfig:
    """The one translation of a TrainConfig into the trainer's static settings (train, evaluate, bench)."""
    return Lr.StaticConfig(env=env_cfg, model=cfg.model, num_envs=cfg.num_envs, rollout_steps=cfg.rollout_steps,
                           self_attention=cfg.self_attention, max_grad_norm=cfg.max_grad_norm,
                           updates_per_call=cfg.updates_per_call,
                           matmul_dtype=preferred_matmul_dtype() if cfg.matmul_dtype == "auto" else cfg.matmul_dtype,
                           attention=attention_impl(cfg), weight_grad=cfg.weight_grad,
                           lstm_product=lstm_product_impl(cfg), stop_loss=stop_loss_on(cfg))


def check_one_cpu_device(cfg: TrainConfig, key: str):
    """A CPU kernel asked for by `key`=kernel runs on one CPU device: GSPMD cannot split a custom call."""
    import jax

    if sharded(cfg):
        raise UserError(f"{key}=kernel runs on one device: use {key}=xla with devices or several processes")
    if jax.default_backend() != "cpu":
        raise UserError(f"{key}=kernel runs on the CPU; this backend is {jax.default_backend()}")


def lstm_product_impl(cfg: TrainConfig) -> str:
    """The LSTM's forward product. auto: the packed kernel for a bfloat16 product on one CPU device with AVX512-BF16
    dot products and no AMX tiles, where it builds; else XLA (AMX CPUs, whose tiles XLA uses; CPUs without bfloat16
    units, where the kernel's portable loop is slow; GPUs; sharded runs, where GSPMD cannot split a custom call).
    On the CPUs it takes, its bits equal XLA's where XLA sums the product in one pass (SSNet's and MJOLNIR-o's
    LSTMs; docs/performance.md)."""
    import jax

    from zson_jax.timing import cpu_flags

    if cfg.lstm_product == "kernel":
        check_one_cpu_device(cfg, "lstm_product")
    if cfg.lstm_product != "auto":
        return cfg.lstm_product
    dtype = preferred_matmul_dtype() if cfg.matmul_dtype == "auto" else cfg.matmul_dtype
    flags = set(cpu_flags().split())
    if dtype != "bfloat16" or sharded(cfg) or jax.default_backend() != "cpu" or "avx512_bf16" not in flags or \
            "amx_bf16" in flags:
        return "xla"
    from zson_jax import kernels

    reason = kernels.product_unavailable_reason()
    if reason:
        kernels.warn_unavailable(reason, what="LSTM product kernel")
        return "xla"
    return "kernel"


def attention_impl(cfg: TrainConfig) -> str:
    """The self-attention's path. auto: the kernel for SSNet's self-attention on one CPU device from
    cfg.attention_kernel_from environments on (below 16 not measured: kept on XLA) where it builds, else XLA
    (GPUs; sharded runs, where GSPMD cannot split a custom call's batch)."""
    import jax

    if cfg.attention == "kernel":
        check_one_cpu_device(cfg, "attention")
    if cfg.attention != "auto":
        return cfg.attention
    if cfg.model != "ssnet" or not cfg.self_attention or sharded(cfg) or jax.default_backend() != "cpu" or \
            cfg.num_envs < cfg.attention_kernel_from:
        return "xla"
    from zson_jax import kernels

    reason = kernels.attend_unavailable_reason()
    if reason:
        kernels.warn_unavailable(reason, what="attention kernel")
        return "xla"
    return "kernel"


@functools.lru_cache(maxsize=8)
def train_functions(static: Lr.StaticConfig):
    """Lr.make_train's functions, built once per static config in a process: the same function objects, so that
    jax's trace and compile caches serve every Experiment of that config (evaluate and visualize after training,
    a test suite's runs)."""
    return Lr.make_train(static)


def sharded(cfg: TrainConfig) -> bool:
    """Whether the run shards its environments over a mesh (several devices, or several processes)."""
    return cfg.devices != 1 or cfg.num_processes > 1


def hparams(cfg: TrainConfig) -> Lr.HParams:
    # Each traced field is named for its TrainConfig key, so the list is derived, not kept twice.
    return Lr.HParams.make(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(Lr.HParams)})


class Experiment:
    """What a config builds: the split, the model's spec, the bank's device arrays, the static config and (for a
    trainable model) the train functions."""

    def __init__(self, cfg: TrainConfig, bank_info=None, vocab_episodes: bool | None = None):
        self.cfg = cfg
        self.split = parse_split(cfg.split)
        self.spec = models.get(cfg.model)
        self.bank, self.info = bank_info or load_bank(cfg.bank or None, detect_distance=cfg.detect_distance)
        # A sharded run builds observations with XLA: GSPMD cannot split the kernel's batch and would gather it.
        observe = "xla" if cfg.observe == "auto" and sharded(cfg) else cfg.observe
        self.env_cfg = E.EnvConfig(num_rows=len(self.split.rows), max_steps=cfg.train_max_steps,
                                   hidden_max_steps=cfg.hidden_max_steps, observe=observe)
        # env.make_params keeps the last few splits' arrays (a sweep's programs share them); partial_reward and
        # its scale are traced (HParams), so the arrays' own copies are never read in training.
        held_out = tuple(np.flatnonzero(EV.scene_pool(self.bank, "val"))) if cfg.holdout_val else ()
        self.env_params = E.make_params(self.bank, self.split, cfg.partial_reward_scale, cfg.glove or None,
                                        tables=self.spec.tables, package=self.info.get("package"),
                                        partial_reward=cfg.partial_reward, exclude=held_out)
        # the vocabulary targets' code only where the run (or, given, any member of its sweep program) draws them
        self.env_params = self.env_params.replace(
            vocab_episodes=bool(cfg.vocab_targets > 0 if vocab_episodes is None else vocab_episodes))
        self.static = static_config(cfg, self.env_cfg)
        self.hp = hparams(cfg)
        if self.spec.trainable:
            self.init, self.update, self.chunk, self.train, self.model = train_functions(self.static)

    def episodes(self, per_room=None, seed=None, scenes=None):
        """The evaluation episode list on the scene set `scenes` (test or val; default the first of the config's
        eval_scenes)."""
        pool = EV.scene_pool(self.bank, scenes or eval_scene_sets(self.cfg.eval_scenes)[0])
        return EV.make_episodes(self.bank, self.split, per_room or self.cfg.eval_episodes_per_room,
                                self.cfg.eval_seed if seed is None else seed, pool)

    def evaluate(self, params, episodes, seed=0, model=None, actions="sampled"):
        """eval.json's dict for this config's model (or `model`, e.g. "random", whose params are {})."""
        model = model or self.cfg.model
        s, n = EV.evaluate(params, model, self.static.model_options, self.env_cfg, self.env_params, episodes, seed,
                           actions=actions)
        res = EV.metrics(episodes, s, n, self.split)
        res["model"] = model
        if actions != "sampled":  # the released evaluation samples; a greedy one says so in its file
            res["actions"] = actions
        return res


def versions() -> dict:
    pk = ("jax", "jaxlib", "flax", "optax", "chex", "numpy", "orbax-checkpoint", "omegaconf")
    data = package_path().parent
    # the bits of a CPU run depend on XLA's thread count (docs/training.md), so what sets it is kept too
    return {"python": platform.python_version(), "platform": platform.platform(),
            "cpus": len(os.sched_getaffinity(0)), "xla_flags": os.environ.get("XLA_FLAGS", ""), "cpu": cpu_info(),
            "packages": {p: metadata.version(p) for p in pk},
            "data_sha256": {f.name: hashlib.sha256(f.read_bytes()).hexdigest()
                            for f in sorted(data.iterdir()) if f.suffix in (".gz", ".txt", ".tsv", ".json")}}


def atomic_write(path: Path, text: str):
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


class Checkpoints:
    """Orbax checkpoints of the whole runner state plus the host counters; writes are atomic (orbax
    finalises a step directory only when complete), so a kill mid-write leaves the previous one usable."""

    def __init__(self, directory: Path):
        import orbax.checkpoint as ocp

        self.ocp = ocp
        self.directory = directory.resolve()
        self.mngr = ocp.CheckpointManager(self.directory, options=ocp.CheckpointManagerOptions(
            max_to_keep=2, create=True, enable_async_checkpointing=False),
            item_handlers=ocp.StandardCheckpointHandler())  # so that item_metadata can read the saved shapes

    def latest(self):
        return self.mngr.latest_step()

    def save(self, step: int, runner, host: dict):
        """Write checkpoint `step`; a failed write (a full disk, a lost directory) is one UserError line naming it
        and what to do, its partial directory removed (orbax never restores one, and its bytes are the space a
        rerun needs), the earlier checkpoints untouched."""
        from flax import serialization

        from zson_jax import errors

        tree = {"runner": serialization.to_state_dict(runner), "host": {k: np.asarray(v) for k, v in host.items()}}
        if jax.process_count() > 1:  # a group's failures (a peer gone mid-save) are distributed.py's to name
            self.mngr.save(step, args=self.ocp.args.StandardSave(tree))
            self.mngr.wait_until_finished()
            return
        errors.mute_stderr()  # a failed write's noise; the failure itself is this method's one line
        try:
            with orbax_quiet():
                self.mngr.save(step, args=self.ocp.args.StandardSave(tree))
                self.mngr.wait_until_finished()
            errors.unmute_stderr()
        except Exception as e:  # TensorStore's ValueError, an OSError, orbax's own: stderr stays muted to the end
            self.close()
            for partial in self.directory.glob(f"{step}.orbax-checkpoint-tmp*"):
                shutil.rmtree(partial, ignore_errors=True)
            last = self.latest()
            again = "rerun with resume=true" + (f" (it continues from checkpoint {last})" if last is not None else "")
            if _no_space(e):
                raise UserError(f"writing checkpoint {step} in {self.directory} failed: no space left on its device; "
                                f"free some space, then {again}") from None
            raise UserError(f"writing checkpoint {step} in {self.directory} failed ({_first_line(e)}); "
                            f"{again}") from None

    def close(self):
        """End orbax's background threads now, so that none is left to print into a closing process."""
        with orbax_quiet():
            try:
                self.mngr.close()
            except Exception:  # a manager whose write failed may fail to close too; its threads are done either way
                pass

    def restore(self, template_runner, host_template: dict, step: int | None = None, fallback: bool = False):
        """(step, runner, host) of checkpoint `step` (the latest where None); UserError where it cannot be restored.
        fallback (a resume): a latest checkpoint whose array files are damaged gives way to the newest intact earlier
        one, said on one stderr line."""
        try:
            with orbax_quiet() if jax.process_count() == 1 else contextlib.nullcontext():
                return self._restore(template_runner, host_template, step)
        except DamagedCheckpoint as e:
            earlier = [s for s in self.mngr.all_steps() if s < e.step]
            message, why = str(e), e.why
            e.__context__ = e.__traceback__ = None  # orbax's failed reads, held by the traceback until collected
            del e
            _collect_quietly()
            if not (fallback and step is None and earlier):
                self.close()
                raise UserError(message) from None
            print(f"zson_jax: {why}; resuming from checkpoint {max(earlier)} instead", file=sys.stderr)
            return self.restore(template_runner, host_template, max(earlier))
        except UserError:
            self.close()
            raise

    def _restore(self, template_runner, host_template: dict, step: int | None):
        from flax import serialization

        step = self.latest() if step is None else step
        target = {"runner": serialization.to_state_dict(template_runner),
                  "host": {k: np.asarray(v) for k, v in host_template.items()}}
        def spec(x):  # a sharded template restores sharded (each process reads its shards)
            if isinstance(x, jax.ShapeDtypeStruct):  # an abstract template (load_run): its shapes and sharding
                return x
            if isinstance(x, jax.Array):
                return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding)
            return jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype)

        # Checked against the saved shapes before reading: a refused restore leaves orbax's reads in flight, whose
        # callbacks then print hundreds of lines of asyncio tracebacks into the user's terminal.
        refuse = lambda why: UserError(f"checkpoint {step} cannot be restored into this config ({why})")  # noqa: E731
        try:
            saved = _shapes(self.mngr.item_metadata(step))
        except Exception as e:  # orbax raises several types for a damaged or foreign directory
            raise refuse(f"its metadata is unreadable: {type(e).__name__}: {str(e).splitlines()[0][:120]}") from None
        want = _shapes(target)
        added = {p for p in want.keys() - saved.keys() if p in ADDED_FIELDS}
        older = _fields(target, added) if added else target
        diff = _first_difference(saved, _shapes(older))
        if diff:
            raise refuse(diff)
        try:
            tree = self.mngr.restore(step, args=self.ocp.args.StandardRestore(jax.tree.map(spec, older)))
        except Exception as e:  # damaged or missing array files (a copy that left out the large ones)
            why = str(e).splitlines()[0].split(" See full TensorStore details")[0][:160]
            earlier = [s for s in self.mngr.all_steps() if s < step]
            hint = (f"; move {self.directory / str(step)} away to resume from checkpoint {max(earlier)}"
                    if earlier else "")
            raise DamagedCheckpoint(step, f"checkpoint {step} cannot be restored into this config (its array files "
                                          f"are missing or damaged: {why}{hint})",
                                    f"checkpoint {step} is damaged ({why})") from None
        tree = _fields(tree, added, template=target) if added else tree
        runner = serialization.from_state_dict(template_runner, tree["runner"])
        host = {k: v.item() for k, v in tree["host"].items()}
        if ("runner", "episodes") in added:
            runner = runner.replace(episodes=jnp.asarray(int(host["episodes"]), jnp.int32))
        return step, runner, host


class DamagedCheckpoint(UserError):
    """A checkpoint whose array files cannot be read; `why`, the short form for the line of a fallback."""

    def __init__(self, step: int, message: str, why: str):
        super().__init__(message)
        self.step, self.why = step, why


@contextlib.contextmanager
def orbax_quiet():
    """orbax's writer and reader threads log a failure at ERROR with its traceback (and, at interpreter exit, their
    unfinished coroutines print more); the caller reports it on one line instead. absl's log is muted meanwhile, and
    a failure's leftover coroutines are collected here, before the process closes, with their noise dropped."""
    import io
    import logging
    import time

    logs = [logging.getLogger(name) for name in ("absl", "asyncio")]  # asyncio: "Task exception was never retrieved"
    levels, hook = [log.level for log in logs], sys.unraisablehook
    for log in logs:
        log.setLevel(logging.CRITICAL)
    try:
        yield
    except BaseException:
        from zson_jax import errors

        errors.ABANDONED_THREADS = True
        with contextlib.redirect_stderr(io.StringIO()):  # TensorStore's reads in flight call back into the closed loop
            time.sleep(0.2)
            _collect_quietly()
        raise
    finally:
        sys.unraisablehook = hook
        for log, level in zip(logs, levels):
            log.setLevel(level)


def _collect_quietly():
    """Collect what a failed orbax read left (coroutines whose reads failed, each printing "Exception ignored" when
    it is finalised) now, with the interpreter's report of them muted."""
    import gc
    import logging

    log = logging.getLogger("asyncio")  # a failed read's task, collected, logs "Task exception was never retrieved"
    hook, level = sys.unraisablehook, log.level
    sys.unraisablehook = lambda _: None
    log.setLevel(logging.CRITICAL)
    try:
        gc.collect()
    finally:
        sys.unraisablehook = hook
        log.setLevel(level)


def _no_space(e: BaseException) -> bool:
    text = str(e)
    return getattr(e, "errno", None) in (errno.ENOSPC, errno.EDQUOT) or "No space left" in text or \
        "RESOURCE_EXHAUSTED" in text


def _first_line(e: BaseException) -> str:
    return f"{type(e).__name__}: " + (str(e).splitlines() or [""])[0].split(" See full TensorStore details")[0][:160]


# Fields added to the checkpointed state since runs were recorded (paths in its state dict), each restored from
# the template where a checkpoint lacks it: env_state.hidden (hide_target), False in every run before it;
# env_state.shuffle (shuffle_rows), 0 in every run before it; env_state.vtarget (vocab_targets), -1 in every run
# before it; the runner's episode count (the learning-rate schedule's clock), then set from the host's count.
ADDED_FIELDS = (("runner", "env_state", "hidden"), ("runner", "env_state", "shuffle"),
                ("runner", "env_state", "vtarget"), ("runner", "episodes"))
ADDED_FILL = {("runner", "env_state", "vtarget"): -1}  # where the template is abstract; the others' is 0


def _shapes(tree) -> dict:
    """Nested dicts of arrays (or orbax's array metadata) -> {path of keys: (shape, dtype)}."""
    out = {}
    for path, x in jax.tree_util.tree_leaves_with_path(tree):
        out[tuple(str(getattr(k, "key", k)) for k in path)] = (tuple(x.shape), np.dtype(x.dtype))
    return out


def _first_difference(saved: dict, want: dict) -> str | None:
    """What first tells the saved arrays from the wanted ones, in words; None where they agree."""
    name = "/".join
    lacks, extra = sorted(want.keys() - saved.keys()), sorted(saved.keys() - want.keys())
    if lacks:
        return f"it lacks {name(lacks[0])}"
    if extra:
        return f"it holds {name(extra[0])}, which this config has not"
    for p in sorted(want):
        if saved[p] != want[p]:
            (s, sd), (w, wd) = saved[p], want[p]
            return f"{name(p)}: saved {sd}{list(s)}, this config {wd}{list(w)}"
    return None


def _fields(tree: dict, paths, template: dict | None = None) -> dict:
    """`tree` (nested dicts, copied along the paths) without the leaves at `paths`, or with the template's there
    (ADDED_FILL's value or 0 where the template is abstract: the added fields' values before they existed)."""
    out = dict(tree)
    for path in paths:
        node, src = out, template
        for k in path[:-1]:
            node[k] = dict(node[k])
            node, src = node[k], None if src is None else src[k]
        if src is None:
            node.pop(path[-1], None)
        else:
            x = src[path[-1]]
            abstract = isinstance(x, jax.ShapeDtypeStruct)
            node[path[-1]] = np.full(x.shape, ADDED_FILL.get(tuple(path), 0), x.dtype) if abstract else x
    return out


def abstract_runner(ex: Experiment):
    """The runner's shapes on the one device (jax.eval_shape of init), the template a checkpoint is read into
    where no runner exists yet (evaluate, visualize): no compile of init."""
    one = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=one),
                        jax.eval_shape(ex.init, jax.random.PRNGKey(ex.cfg.seed), ex.hp, ex.env_params))


def load_run(run_dir: Path, checkpoint: int = -1):
    """A training run's directory -> (config, Experiment, its checkpoint steps, the restored step, the runner at
    that step; -1: the latest). UserError for a directory that holds no run or no such checkpoint."""
    if not (run_dir / "config.json").exists():
        raise UserError(f"run_dir={str(run_dir)!r} is not a run directory (no config.json)")
    try:
        cfg = TrainConfig(**from_saved(json.loads((run_dir / "config.json").read_text())))
    except (TypeError, ValueError) as e:
        raise UserError(f"{run_dir / 'config.json'} is not a zson_jax training config: {e}")
    ex = Experiment(cfg)
    ckpt = Checkpoints(run_dir / "checkpoints")
    steps = ckpt.mngr.all_steps()
    if not steps:
        raise UserError(f"no checkpoint in {run_dir / 'checkpoints'}")
    if checkpoint >= 0 and checkpoint not in steps:
        raise UserError(f"checkpoint={checkpoint} not found; available: {', '.join(map(str, steps))}")
    step, runner, _ = ckpt.restore(abstract_runner(ex), {"updates": 0, "episodes": 0, "env_steps": 0},
                                   checkpoint if checkpoint >= 0 else None)
    return cfg, ex, list(steps), step, runner


def check_out_dir(cfg: TrainConfig):
    """What preparing cfg.out_dir would write, decided without writing: None for a new run directory, else the
    config.json of the resumed run as this resume sets it. UserError if the directory holds a run and resume
    is off, or a run of another config."""
    out = Path(cfg.out_dir)
    conf = out / "config.json"
    if not conf.exists():
        return None
    if not cfg.resume:
        raise UserError(f"out_dir {out} already holds a run (config.json); pass resume=true to continue it or "
                        f"choose another out_dir")
    try:
        old = from_saved(json.loads(conf.read_text()))
    except json.JSONDecodeError:
        raise UserError(f"{conf} is not valid JSON: cannot resume from it")
    new = to_dict(cfg)
    diff = sorted(k for k in new if k not in RUN_INDEPENDENT and old.get(k) != new[k])
    if diff:
        changes = ", ".join(f"{k}: {old.get(k)!r} -> {new[k]!r}" for k in diff)
        raise UserError(f"checkpoint in {out} is from a different config ({changes}); give its values to "
                        f"continue it, or choose another out_dir")
    old_total = old.get("total_episodes", new["total_episodes"])
    if new["total_episodes"] < old_total:
        done = episodes_logged(out / "metrics.jsonl")
        if done > new["total_episodes"]:
            raise UserError(f"total_episodes={new['total_episodes']} is below the {done:,} episodes {out} has "
                            f"trained (its total_episodes is {old_total}): config.json would say less than what "
                            f"was trained; give total_episodes={old_total}, or at least {done}")
    # The run-independent keys as this resume sets them (a raised total_episodes says how long the run
    # now is), so that config.json keeps describing the run; resume itself stays as first recorded.
    new["resume"] = old.get("resume", False)
    return new


def episodes_logged(metrics: Path) -> int:
    """The most training episodes a run's metrics.jsonl records (0 where there is none; torn lines skipped)."""
    try:
        lines = metrics.read_text().splitlines()
    except OSError:
        return 0
    best = 0
    for ln in lines:
        try:
            best = max(best, int(json.loads(ln).get("episodes", 0)))
        except (ValueError, TypeError, AttributeError):
            continue
    return best


def check_writable(out: Path):
    """UserError unless `out` can be created and written: a directory made and removed at once in its nearest
    existing ancestor (permission bits say nothing to root or of /proc), nothing left behind."""
    import tempfile

    probe = out
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise UserError(f"out_dir {out} is not writable: {probe} is not a directory")
    try:
        os.rmdir(tempfile.mkdtemp(dir=probe, prefix=".zson_write_test"))
    except OSError as e:
        raise UserError(f"out_dir {out} is not writable: {e.strerror}")


def writable(out: Path):
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write_test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise UserError(f"out_dir {out} is not writable: {e.strerror}")


_HELD: dict[Path, int] = {}  # out_dir -> the open descriptor of its lock, held until this process ends


def hold_out_dir(out: Path):
    """Lock `out` for this process (an flock on out/.lock, which the kernel lets go when the process ends, however
    it ends), so that a second run or sweep started into the same directory stops before writing anything there,
    where it would train from the same checkpoint and interleave its files with the first's. UserError if a live
    process holds it."""
    import fcntl

    out = out.resolve()
    if out in _HELD:
        return
    writable(out)
    fd = os.open(out / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        pid = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
        os.close(fd)
        raise UserError(f"out_dir {out} is in use by another process (pid {pid}); wait for it to end or stop it, "
                        f"or choose another out_dir")
    os.ftruncate(fd, 0)
    os.pwrite(fd, str(os.getpid()).encode(), 0)
    _HELD[out] = fd


def release_out_dirs():
    """Let go of every directory this process holds (hold_out_dir): a command's run is over."""
    while _HELD:
        os.close(_HELD.popitem()[1])


def prepare_out_dir(cfg: TrainConfig, resumed=False) -> Path:
    """Create or update cfg.out_dir's config.json and versions.json (`resumed`: what check_out_dir said), once
    this process holds the directory (hold_out_dir)."""
    out = Path(cfg.out_dir)
    conf = out / "config.json"
    hold_out_dir(out)
    resumed = check_out_dir(cfg) if resumed is False else resumed
    if resumed is not None:
        atomic_write(conf, json.dumps(resumed, indent=1))
    else:
        atomic_write(conf, json.dumps(to_dict(cfg), indent=1))
        atomic_write(out / "versions.json", json.dumps(versions(), indent=1))
    return out
