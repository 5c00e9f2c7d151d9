"""Typed, validated `key=value` configuration for training and evaluation (OmegaConf structured configs)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from zson_jax.errors import HELP_FLAGS, HelpRequested, UserError, closest

@dataclasses.dataclass
class TrainConfig:
    split: str = "14_8"  # 18_4, 14_8, normal, or a comma list of unseen target classes
    model: str = "ssnet"  # ssnet, zs_baseline, mjolnir (random: evaluate only); see zson_jax/models/
    self_attention: bool = True  # SSNet's self-attention over the detection rows (false: the paper's ablation)
    matmul_dtype: str = "auto"  # the LSTM product's (95% of FLOPs): bfloat16 (float32 sums), float32, auto (docs/training.md)
    observe: str = "auto"  # how observations are built, same bits: kernel (CPU), xla, auto (kernel on 1 CPU device)
    attention: str = "auto"  # SSNet's self-attention: kernel (CPU), xla, auto (kernel on 1 CPU device); float32 rounding apart
    attention_kernel_from: int = 16  # environments from which attention=auto takes the kernel (runs before it: 64)
    weight_grad: str = "hoisted"  # the LSTM kernel's gradient: one product per update, or per_step (runs before it); float32 rounding apart
    lstm_product: str = "auto"  # the LSTM's bfloat16 forward product: kernel (CPU, the kernel packed once per update), xla, auto (kernel on 1 CPU device with AVX512-BF16 and no AMX); float32 rounding apart
    partial_reward: bool = True  # the semantic reward for seeing objects similar to the target (false: ablation)
    partial_reward_scale: float = 1.0  # the paper's 1.0; the released code used 0.1
    hide_target: float = 0.25  # share of training episodes whose target's own row is hidden (SSNet; beyond the paper)
    hidden_partial_reward: bool = False  # the partial reward in those episodes (false: step penalty and success only)
    failed_done_reward: float = 0.0  # the reward of a Done without the target in view (Algorithm 1: 0; beyond the paper)
    shuffle_rows: float = 0.0  # share of training episodes whose detection rows are permuted (SSNet; beyond the paper)
    vocab_targets: float = 0.5  # share of training episodes seeking a vocabulary class beyond the 22 targets (SSNet; beyond the paper)
    train_max_steps: int = 30  # actions per training episode at most (the paper's 30; evaluation keeps 100 / 200)
    hidden_max_steps: int = 0  # the same for an episode that hide_target hides (0: train_max_steps; beyond the paper)
    stop_loss_coef: float = 0.0  # weight of a supervised loss on Done's probability: the target in view or not (beyond the paper)
    stop_out_of_view_weight: float = 1.0  # weight of that loss's steps without the target in view (w: Done's odds w-fold lower)
    stop_loss_decay_episodes: int = 0  # training episodes over which stop_loss_coef falls linearly to 0 (0: held)
    holdout_val: bool = False  # train without the validation scenes, so that scenes=val measures rooms never trained in
    detect_distance: float = 1.5  # metres within which objects are detected (SPEC: 1.5; success stays 1.5 m)
    seed: int = 0  # fixes parameters, episodes and sampled actions
    # the recipe (docs/training.md, "Choosing the recipe"; study r35, chosen on the validation scenes): 16
    # environments x 5 steps, lr 1e-3 falling to 1e-4 over the first 300,000 episodes, an entropy floor of 0.5 nats,
    # and SSNet's hide_target=0.25 hidden_partial_reward=false vocab_targets=0.5 above (other models: 0, true, 0)
    num_envs: int = 16  # environments stepped together (one synchronous A2C batch)
    rollout_steps: int = 5  # steps per environment between updates
    total_episodes: int = 900_000  # the paper's budget
    lr: float = 1e-3  # Adam (amsgrad) learning rate
    lr_final_scale: float = 0.1  # the learning rate at lr_decay_episodes as a share of lr, reached linearly (1: constant)
    lr_decay_episodes: int = 300_000  # training episodes over which the learning rate falls to lr x lr_final_scale
    gamma: float = 0.99  # discount
    gae_tau: float = 1.0  # GAE lambda (1.0: the released code's n-step returns)
    entropy_coef: float = 0.01  # weight of the policy's entropy bonus
    entropy_floor: float = 0.5  # nats: while the batch's policy entropy is below it, the bonus weighs more (0: off)
    entropy_floor_coef: float = 0.1  # what the bonus's weight rises by below entropy_floor
    value_coef: float = 0.5  # weight of the value loss
    max_grad_norm: float = 100.0  # global gradient-norm clip
    adam_eps: float = 1e-3  # Adam's epsilon (the released 1e-3; on batch means it damps most of the LSTM's updates)
    updates_per_call: int = 20  # updates per compiled call (one progress-bar tick)
    checkpoint_every: int = 200  # updates between checkpoints
    eval_every: int = 0  # training episodes between evaluations; 0: only at the end
    eval_scenes: str = "test"  # where a run evaluates: test (the 40 test scenes), val (to choose hyperparameters), val+test
    eval_episodes_per_room: int = 250  # evaluation episodes per room type and class group (250: the 2,000 of the paper)
    eval_seed: int = 0  # fixes the evaluation episode list
    devices: int = 1  # data parallelism: shard the environments over this many devices of each process (0: all)
    coordinator: str = ""  # HOST:PORT of process 0, for a run over several processes (zson_jax/distributed.py)
    num_processes: int = 1  # processes of the run, each on its share of the environments
    process_id: int = 0  # this process's index, 0..num_processes-1
    peer_timeout: int = 600  # seconds without progress after which a process of a group stops with an error
    glove: str = ""  # a GloVe text file; empty: the packaged 106 vectors
    bank: str = ""  # a scene file of `python -m zson_jax.scenes import`; empty: the packaged 120 iTHOR scenes
    out_dir: str = "runs/default"  # the run directory (config, metrics, checkpoints, evaluations)
    resume: bool = False  # continue the run in out_dir from its latest checkpoint
    preset: str = ""  # quick: the README's short run; paper: the paper's 900,000 episodes; recipe: the default recipe's


PRESETS: dict[str, dict[str, Any]] = {
    # A short real run (see README): 16 environments x 5 steps make the most updates per second, and at this
    # budget learning is bound by updates; seeds 0, 1 and 2 all take off within it (docs/training.md). Without
    # the hidden and vocabulary episodes (r11's recipe): with them 25,000 episodes leave unseen targets below
    # random actions' SR, a phase such runs leave by 100,000 (docs/training.md, "Choosing the recipe").
    "quick": {"num_envs": 16, "rollout_steps": 5, "total_episodes": 25_000, "lr": 1e-3,
              "eval_episodes_per_room": 100, "checkpoint_every": 500, "hide_target": 0.0, "vocab_targets": 0.0},
    # What the paper trains, at its budget with an evaluation every 100,000 episodes (its Fig. 4): the recipe's A2C
    # schedule and the paper's episodes only, the same for every model (the baselines' recipe).
    "paper": {"num_envs": 16, "rollout_steps": 5, "total_episodes": 900_000, "lr": 1e-3, "lr_final_scale": 0.1,
              "lr_decay_episodes": 300_000, "entropy_floor": 0.5, "eval_every": 100_000, "hide_target": 0.0,
              "vocab_targets": 0.0},
    # The default recipe at the paper's budget: the same schedule with SSNet's hidden-target and vocabulary-target
    # episodes, beyond the paper (what preset=paper was before it became the paper's own).
    "recipe": {"num_envs": 16, "rollout_steps": 5, "total_episodes": 900_000, "lr": 1e-3, "lr_final_scale": 0.1,
               "lr_decay_episodes": 300_000, "entropy_floor": 0.5, "eval_every": 100_000},
}

# Keys added after runs were recorded, with the value those runs used (their config.json lacks the key).
LEGACY_DEFAULTS = {"matmul_dtype": "float32", "eval_scenes": "test", "bank": "", "num_processes": 1,
                   "attention": "xla", "weight_grad": "per_step", "attention_kernel_from": 64,
                   # added with their defaults equal to what runs computed before them, so that those resume
                   "hide_target": 0.0, "lr_final_scale": 1.0, "lr_decay_episodes": 900_000, "entropy_floor": 0.0,
                   "entropy_floor_coef": 0.1, "shuffle_rows": 0.0, "hidden_partial_reward": True,
                   "holdout_val": False, "failed_done_reward": 0.0, "train_max_steps": 30,
                   "detect_distance": 1.5, "vocab_targets": 0.0, "hidden_max_steps": 0,
                   "stop_loss_coef": 0.0, "stop_out_of_view_weight": 1.0, "stop_loss_decay_episodes": 0,
                   "adam_eps": 1e-3, "lstm_product": "xla"}


def from_saved(saved: dict) -> dict:
    """A saved config.json as today's keys: what older runs lack takes the value they ran with."""
    return {**LEGACY_DEFAULTS, **saved}


# Keys whose change does not alter what a run computes up to its end (resuming with them changed is allowed):
# total_episodes only says where to stop, so a finished run can be extended with resume=true.
# observe only picks how the same observations are computed.
# preset only names a set of keys; the keys themselves are compared.
RUN_INDEPENDENT = {"out_dir", "resume", "eval_every", "eval_scenes", "checkpoint_every", "total_episodes", "observe",
                   "coordinator", "process_id", "peer_timeout", "preset"}


def help_text(cls) -> str:
    """The keys of the dataclass `cls` with their defaults and the comments beside them in its source, and the
    presets where the keys are train's: what `--help` prints after the command's own description."""
    import inspect
    import re

    notes = {}
    for line in inspect.getsource(cls).splitlines():
        m = re.match(r"\s+(\w+)\s*:[^#]*#\s*(.*)$", line)
        if m:
            notes[m.group(1)] = m.group(2)
    show = lambda v: str(v).lower() if isinstance(v, bool) else str(v)  # noqa: E731  (as typed: true, not True)
    rows = [(f"{f.name}={show(f.default)}", notes.get(f.name, "")) for f in dataclasses.fields(cls)]
    width = max(len(r[0]) for r in rows) + 2
    out = ["keys (key=value, shown with its default):"] + [f"  {k:<{width}}{note}".rstrip() for k, note in rows]
    if cls is TrainConfig:
        out += ["", "presets (preset=NAME sets these; keys given beside it win):"]
        out += [f"  {name}: " + " ".join(f"{k}={show(v)}" for k, v in values.items()) for name, values in PRESETS.items()]
    return "\n".join(out)


def key_values(cls, argv: list[str]) -> list[tuple[str, str]]:
    """`key=value` strings -> (key, value) pairs, every key a field of the dataclass `cls` (UserError if not);
    HelpRequested where an argument asks for help."""
    if any(a in HELP_FLAGS for a in argv):
        raise HelpRequested(help_text(cls))
    fields = {f.name for f in dataclasses.fields(cls)}
    out = []
    for arg in argv:
        if "=" not in arg:
            raise UserError(f"argument {arg!r} is not key=value" + closest(arg, fields))
        k, v = arg.split("=", 1)
        if k not in fields:
            raise UserError(f"unknown key {k!r}" + closest(k, fields))
        out.append((k, v))
    return out


def parse_overrides(cls, argv: list[str]):
    """`key=value` strings -> a validated instance of the dataclass `cls`; UserError on any mistake."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    pairs = dict(key_values(cls, argv))
    base = OmegaConf.structured(cls)
    preset = pairs.get("preset", "")
    if preset:
        if preset not in PRESETS:
            raise UserError(f"unknown preset {preset!r}: presets are {', '.join(PRESETS)}" + closest(preset, PRESETS))
        base = OmegaConf.merge(base, PRESETS[preset])
    for k, v in pairs.items():
        try:
            if fields[k].type in (str, "str"):  # taken verbatim: YAML would read 14_8 as the integer 148
                base[k] = v
            else:
                base = OmegaConf.merge(base, OmegaConf.from_dotlist([f"{k}={v}"]))
        except OmegaConfBaseException:
            t = fields[k].type
            tname = t if isinstance(t, str) else t.__name__
            raise UserError(f"{k}={v!r}: expected a value of type {tname}")
    cfg = OmegaConf.to_object(base)
    kept = _resumed_preset(cfg, pairs, preset)
    neutral_where_unused(cfg, set(pairs) | set(PRESETS.get(preset, {})) | kept)
    resolve_matmul_dtype(cfg)
    resolve_lstm_product(cfg)
    validate(cfg)
    return cfg


def _resumed_preset(cfg, pairs: dict, preset: str) -> set[str]:
    """A resume keeps what its preset set when the run started: the keys of the preset that the command does not give
    take the values of the run's config.json where that names the same preset (so a run started under an earlier
    definition of a preset resumes as it ran). The keys so taken."""
    if not (preset and getattr(cfg, "resume", False) and hasattr(cfg, "out_dir")):
        return set()
    try:
        saved = from_saved(json.loads((Path(cfg.out_dir) / "config.json").read_text()))
    except (OSError, ValueError, TypeError):  # none, or unreadable: check_out_dir's to report
        return set()
    if not isinstance(saved, dict) or saved.get("preset") != preset:
        return set()
    kept = {k for k in PRESETS[preset] if k not in pairs and k in saved}
    for k in kept:
        setattr(cfg, k, saved[k])
    return kept


# SSNet's recipe keys (they act on its detection rows) and the values with which they do nothing
SSNET_ONLY = {"hide_target": 0.0, "shuffle_rows": 0.0, "vocab_targets": 0.0}


def neutral_values(model: str, hide_target) -> dict:
    """The recipe keys that cannot act for this model and share of hidden episodes, with the values at which they
    do nothing: SSNet's shares for another model, hidden_partial_reward where no episode is hidden."""
    return {**(SSNET_ONLY if model != "ssnet" else {}), **({"hidden_partial_reward": True} if hide_target == 0.0 else {})}


def neutral_where_unused(cfg, given: set[str]):
    """The recipe's SSNet-only defaults made neutral where they cannot act (neutral_values), so that config.json
    says what ran. A value given on the command line (or by the preset) stays, so that a contradiction is still
    refused by validate."""
    model = getattr(cfg, "model", "ssnet")
    hide = getattr(cfg, "hide_target", None)
    if model != "ssnet" and "hide_target" not in given:
        hide = SSNET_ONLY["hide_target"]  # the share it is about to take
    for k, v in neutral_values(model, hide).items():
        if hasattr(cfg, k) and k not in given:
            setattr(cfg, k, v)


def stop_loss_on(cfg) -> bool:
    """Whether the program holds the supervised stop loss (a static switch: learning.StaticConfig.stop_loss)."""
    return getattr(cfg, "stop_loss_coef", 0.0) > 0


def resolve_matmul_dtype(cfg):
    """matmul_dtype=auto made concrete, so that config.json says what ran: a resumed run keeps its own (from its
    config.json), anything else takes this machine's (timing.preferred_matmul_dtype)."""
    if getattr(cfg, "matmul_dtype", None) != "auto":
        return
    from zson_jax.models.layers import MATMUL_DTYPES
    from zson_jax.timing import preferred_matmul_dtype

    saved = None
    if getattr(cfg, "resume", False):
        try:  # an unreadable config.json is check_out_dir's to report
            saved = from_saved(json.loads((Path(cfg.out_dir) / "config.json").read_text()))["matmul_dtype"]
        except (OSError, ValueError, TypeError):
            pass
    cfg.matmul_dtype = saved if saved in MATMUL_DTYPES else preferred_matmul_dtype()


def resolve_lstm_product(cfg):
    """lstm_product=auto on a resume takes the run's own (its config.json's; XLA's for a run recorded before the
    key), so that a run keeps its product and resumes; a new run keeps auto, which run.lstm_product_impl
    resolves by the machine."""
    if getattr(cfg, "lstm_product", None) != "auto" or not getattr(cfg, "resume", False):
        return
    try:  # an unreadable config.json is check_out_dir's to report
        saved = from_saved(json.loads((Path(cfg.out_dir) / "config.json").read_text()))["lstm_product"]
    except (OSError, ValueError, TypeError, KeyError):
        return
    if saved in ("kernel", "xla"):
        cfg.lstm_product = saved


def validate(cfg):
    positive_int = ("num_envs", "rollout_steps", "total_episodes", "updates_per_call", "checkpoint_every",
                    "eval_episodes_per_room", "attention_kernel_from", "train_max_steps")
    for k in positive_int:
        if hasattr(cfg, k) and getattr(cfg, k) <= 0:
            raise UserError(f"{k}={getattr(cfg, k)}: must be positive")
    limit = getattr(cfg, "train_max_steps", TrainConfig.train_max_steps)  # bench trains with the default limit
    if hasattr(cfg, "rollout_steps") and cfg.rollout_steps > limit:
        raise UserError(f"rollout_steps={cfg.rollout_steps}: must not exceed the training episode limit "
                        f"train_max_steps={limit}")
    hidden_limit = getattr(cfg, "hidden_max_steps", 0)
    if hidden_limit < 0:
        raise UserError(f"hidden_max_steps={hidden_limit}: must not be negative (0: train_max_steps)")
    if hidden_limit and hasattr(cfg, "rollout_steps") and cfg.rollout_steps > hidden_limit:
        raise UserError(f"rollout_steps={cfg.rollout_steps}: must not exceed the hidden episodes' limit "
                        f"hidden_max_steps={hidden_limit}")
    if hasattr(cfg, "detect_distance") and not 0 < cfg.detect_distance < float("inf"):
        raise UserError(f"detect_distance={cfg.detect_distance}: metres, must be positive and finite")
    if hasattr(cfg, "lr") and not cfg.lr > 0:
        raise UserError(f"lr={cfg.lr}: must be positive")
    for k in ("gamma", "gae_tau"):
        if hasattr(cfg, k) and not 0 <= getattr(cfg, k) <= 1:
            raise UserError(f"{k}={getattr(cfg, k)}: must be in [0, 1]")
    if hasattr(cfg, "devices"):
        import jax

        local = len(jax.local_devices())
        n = cfg.devices or local
        if cfg.devices < 0 or n > local:
            raise UserError(f"devices={cfg.devices}: this machine has {local} device(s)")
        total = n * getattr(cfg, "num_processes", 1)
        if cfg.num_envs % total:
            raise UserError(f"num_envs={cfg.num_envs} does not split evenly over {total} devices")
        if getattr(cfg, "num_processes", 1) != jax.process_count():
            raise UserError(f"num_processes={cfg.num_processes}, but this process belongs to a group of "
                            f"{jax.process_count()} (pass coordinator=HOST:PORT num_processes=N process_id=I)")
    for k in ("entropy_coef", "entropy_floor", "entropy_floor_coef", "value_coef", "partial_reward_scale",
              "max_grad_norm", "eval_every", "peer_timeout", "stop_loss_coef",
              "stop_out_of_view_weight", "stop_loss_decay_episodes"):
        v = getattr(cfg, k, 0)
        if not v >= 0:  # NaN too, before a compile that would end in NaN
            raise UserError(f"{k}={v}: must not be negative" + ("" if v == v else ", nor NaN"))
    if hasattr(cfg, "adam_eps") and not (0 < cfg.adam_eps < float("inf")):
        raise UserError(f"adam_eps={cfg.adam_eps}: must be positive and finite (Adam divides by sqrt(nu) + adam_eps, "
                        f"and nu is 0 for a parameter that has had no gradient)")
    for k in ("eval_scenes", "scenes"):
        from zson_jax.vocab import SCENE_SETS, eval_scene_sets

        if not hasattr(cfg, k):
            continue
        sets = eval_scene_sets(getattr(cfg, k)) if k == "eval_scenes" else (getattr(cfg, k),)
        bad = [s for s in sets if s not in SCENE_SETS]
        if bad or len(set(sets)) < len(sets):
            both = " (or both, as val+test)" if k == "eval_scenes" else ""
            raise UserError(f"{k}={getattr(cfg, k)!r}: must be one of {', '.join(SCENE_SETS)}{both}"
                            + (closest(bad[0], SCENE_SETS) if bad else ""))
    if hasattr(cfg, "matmul_dtype"):
        from zson_jax.models.layers import MATMUL_DTYPES

        if cfg.matmul_dtype not in MATMUL_DTYPES:  # auto is resolved before validation
            valid = ("auto", *MATMUL_DTYPES)
            raise UserError(f"matmul_dtype={cfg.matmul_dtype!r}: must be one of {', '.join(valid)}"
                            + closest(cfg.matmul_dtype, valid))
    if hasattr(cfg, "lr_final_scale") and not 0.0 <= cfg.lr_final_scale <= 1.0:
        raise UserError(f"lr_final_scale={cfg.lr_final_scale}: a share of lr, from 0 to 1")
    if hasattr(cfg, "lr_decay_episodes") and not cfg.lr_decay_episodes > 0:
        raise UserError(f"lr_decay_episodes={cfg.lr_decay_episodes}: must be positive")
    for k, what in (("hide_target", "its rows input and partial reward"), ("shuffle_rows", "its rows input"),
                    ("vocab_targets", "its rows input and partial reward")):
        if getattr(cfg, k, 0.0) == 0.0:
            continue
        if not 0.0 <= getattr(cfg, k) <= 1.0:
            raise UserError(f"{k}={getattr(cfg, k)}: a share of the training episodes, from 0 to 1")
        if getattr(cfg, "model", "ssnet") != "ssnet":
            raise UserError(f"{k} is SSNet's ({what}); model={cfg.model}")
    if getattr(cfg, "vocab_targets", 0.0) > 0.0 and getattr(cfg, "detect_distance", 1.5) != 1.5:
        raise UserError(f"vocab_targets judges a vocabulary target's success by its detection, which is the success "
                        f"test only at detect_distance=1.5; detect_distance={cfg.detect_distance} (vocab_targets=0 "
                        f"turns them off)")
    if not getattr(cfg, "failed_done_reward", 0.0) <= 0.0:
        raise UserError(f"failed_done_reward={cfg.failed_done_reward}: a penalty, at most 0 (a reward for failing "
                        f"would teach Done everywhere)")
    if not getattr(cfg, "hidden_partial_reward", True) and getattr(cfg, "hide_target", 0.0) == 0.0:
        raise UserError("hidden_partial_reward=false acts only in the episodes that hide_target hides; hide_target=0")
    if getattr(cfg, "hidden_max_steps", 0) and getattr(cfg, "hide_target", 0.0) == 0.0:
        raise UserError(f"hidden_max_steps={cfg.hidden_max_steps} acts only in the episodes that hide_target hides; "
                        f"hide_target=0")
    if getattr(cfg, "stop_out_of_view_weight", 1.0) != 1.0 and getattr(cfg, "stop_loss_coef", 0.0) == 0.0:
        raise UserError(f"stop_out_of_view_weight={cfg.stop_out_of_view_weight} weighs a part of the stop loss; "
                        f"stop_loss_coef=0 turns that loss off")
    if getattr(cfg, "stop_loss_decay_episodes", 0) and getattr(cfg, "stop_loss_coef", 0.0) == 0.0:
        raise UserError(f"stop_loss_decay_episodes={cfg.stop_loss_decay_episodes} schedules the stop loss's weight; "
                        f"stop_loss_coef=0 turns that loss off")
    if hasattr(cfg, "weight_grad"):
        from zson_jax.learning import WEIGHT_GRADS

        if cfg.weight_grad not in WEIGHT_GRADS:
            raise UserError(f"weight_grad={cfg.weight_grad!r}: must be one of {', '.join(WEIGHT_GRADS)}"
                            + closest(cfg.weight_grad, WEIGHT_GRADS))
    if hasattr(cfg, "observe"):
        from zson_jax.env import OBSERVE_IMPLS, EnvConfig, use_kernel

        if cfg.observe not in OBSERVE_IMPLS:
            raise UserError(f"observe={cfg.observe!r}: must be one of {', '.join(OBSERVE_IMPLS)}"
                            + closest(cfg.observe, OBSERVE_IMPLS))
        if cfg.observe == "kernel":
            use_kernel(EnvConfig(num_rows=1, observe="kernel"))  # builds it now: an error before any output
    if hasattr(cfg, "lstm_product"):
        _check_choice(cfg, "lstm_product", ("auto", "kernel", "xla"))
        if cfg.lstm_product == "kernel":
            if getattr(cfg, "matmul_dtype", "bfloat16") != "bfloat16":
                raise UserError(f"lstm_product=kernel is the bfloat16 product; matmul_dtype={cfg.matmul_dtype}")
            from zson_jax import kernels

            reason = kernels.product_unavailable_reason()  # builds it now: an error before any output
            if reason:
                raise UserError(f"lstm_product=kernel: the product kernel is unavailable ({reason})")
    if hasattr(cfg, "attention"):
        _check_choice(cfg, "attention", ("auto", "kernel", "xla"))
        if cfg.attention == "kernel":
            model, sa = getattr(cfg, "model", "ssnet"), getattr(cfg, "self_attention", True)
            if model != "ssnet" or not sa:
                raise UserError(f"attention=kernel is SSNet's self-attention; model={model} self_attention="
                                f"{str(sa).lower()} has none")
            from zson_jax import kernels

            reason = kernels.attend_unavailable_reason()  # builds it now: an error before any output
            if reason:
                raise UserError(f"attention=kernel: the attention kernel is unavailable ({reason})")
    if getattr(cfg, "model", ""):
        from zson_jax import models

        models.get(cfg.model)  # an unknown name: one line with the valid ones
        if not getattr(cfg, "self_attention", True) and cfg.model != "ssnet":
            raise UserError(f"self_attention=false is SSNet's ablation; model={cfg.model} has no self-attention")
    if hasattr(cfg, "split"):
        from zson_jax.vocab import parse_split

        parse_split(cfg.split)


def _check_choice(cfg, key: str, choices: tuple[str, ...]):
    value = getattr(cfg, key)
    if value not in choices:
        raise UserError(f"{key}={value!r}: must be one of {', '.join(choices)}" + closest(value, choices))


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)
