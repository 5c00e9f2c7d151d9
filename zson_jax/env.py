"""The navigation environment as pure functions over the scene bank (gymnax style).

`reset` draws a training episode, `step` applies an action with same-step auto-reset by select. What the agent
sees and which partial reward it earns are functions that the EnvConfig carries (NAVIX's `observation_fn`), so
that one environment serves every model (models/: each spec names its own): `rows_observation` builds the
SSNet input, the detection rows of the split's vocabulary (unseen classes removed) with the cosine similarity
of each row's class to the target as a 5th column; `semantic_reward` is the paper's partial reward. Tables
that only one model's functions read live in `EnvParams.extra`. The previous action's probabilities, the
other part of the models' input, belong to the agent and live in the rollout carry.

Training episodes (SPEC section 5; our choices where it is silent): a room type uniformly; a training scene
of that room uniformly among those with at least one seen target that can be found; a target uniformly among
the split's seen targets of the room whose success is reachable in that scene; a start position uniformly
among the scene's positions, a rotation uniformly of the 8, horizon 0. Start poses that already see the
target (L = 1) are kept, as in the released code. Beyond the paper, `vocab_targets` gives a share of the
episodes a target among the vocabulary classes that are not one of the 22 (`EnvParams.vocab_rows`).
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from zson_jax import kernels
from zson_jax.embeddings import class_matrix, cosine_matrix
from zson_jax.errors import UserError
from zson_jax.actions import DONE
from zson_jax.recent import Recent, file_key
from zson_jax.scenes import NUM_ROT, SceneBank, pose_index
from zson_jax.vocab import ROOM_TYPES, TARGETS, VOCAB, VOCAB_INDEX, Split

OBSERVE_IMPLS = ("auto", "kernel", "xla")
STEP_PENALTY = -0.01
SUCCESS_REWARD = 5.0


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static settings: they fix shapes or code paths. `observation` and `partial` default to SSNet's
    (`rows_observation`, `semantic_reward`, defined below; None stands for them)."""

    num_rows: int  # detection rows after unseen removal (97, 93, 101, ...)
    max_steps: int = 30  # training episode limit
    hidden_max_steps: int = 0  # the limit of a training episode whose target row is hidden (0: max_steps)
    observe: str = "auto"  # "kernel" (CPU, kernels.py), "xla", or "auto": the kernel where it is available
    observation: Callable | None = None  # (cfg, params, pose, target) -> what the agent sees (one environment)
    partial: Callable | None = None  # (params, state, next_pose) -> (gain, reward if gain, state after a gain)


@struct.dataclass
class EnvParams:
    bank: SceneBank
    cos: jax.Array  # (num_rows, 22) cosine similarity of each kept vocabulary row to each target
    cos_t: jax.Array  # (22, num_rows) the same, one contiguous row per target
    row_of_vocab: jax.Array  # (102,) row of each vocabulary class, -1 if removed; entry 101 (= index -1) pads
    row_slot: jax.Array  # (N, num_rows) int8: detection slot k of each kept row at each pose, K if not visible
    slot_feat: jax.Array  # (N, K + 1, 4) [1, xc, yc, area] of each detection slot; slot K is all zeros
    det_offset: jax.Array  # (N + 1,) int32: the kept detections of pose p are det_row/det_feat[off[p]:off[p+1]]
    det_row: jax.Array  # (D,) int8 row of each kept detection (the kernel's compact form of row_slot)
    det_feat: jax.Array  # (D, 4) [1, xc, yc, area]
    obs_template: jax.Array  # (22, num_rows, 5) an observation that sees nothing: zeros, CS in column 4
    cs_max: jax.Array  # (N, 22) largest cosine similarity to each target among the kept rows visible at a pose
    cs_max_hidden: jax.Array  # (N, 22) the same without the target's own row (an episode with its row hidden)
    target_row: jax.Array  # (22,) int32: the input row of each target's own class, -1 where removed (unseen)
    hidden_cs: jax.Array  # (22,) the CS a hidden target's row shows: the median of the other rows' CS to it
    room_scenes: jax.Array  # (4, 20) training scenes of each room type usable for training, padded
    room_num_scenes: jax.Array  # (4,)
    room_ids: jax.Array  # (4,) the room types with training scenes, padded (an imported scene set may lack some)
    num_rooms: jax.Array  # () how many
    slot_ok: jax.Array  # (S, 6) bool: slot is a seen target whose success is reachable
    partial_reward_scale: jax.Array  # () float, traced so that sweeps can vary it
    partial_reward: jax.Array  # () bool, traced: the ablation without the partial reward shares the program
    hide_target: jax.Array  # () float, traced: the share of training episodes whose target row is hidden
    hidden_partial_reward: jax.Array  # () bool, traced: the partial reward in those episodes (false: none there)
    failed_done_reward: jax.Array  # () float, traced: the reward of a Done without the target in view (Algorithm 1: 0)
    shuffle_rows: jax.Array  # () float, traced: the share of training episodes whose input rows are permuted
    vocab_targets: jax.Array  # () float, traced: the share of training episodes whose target is a vocabulary class
    row_cos_t: jax.Array  # (num_rows, num_rows) cosine similarity of each kept row's class, as a target, to each row
    row_hidden_cs: jax.Array  # (num_rows,) the CS its hidden row shows, as hidden_cs does for the 22
    vocab_rows: jax.Array  # (S, V) the rows a vocabulary-target episode of the scene draws from, padded
    vocab_count: jax.Array  # (S,) how many
    extra: dict = struct.field(default_factory=dict)  # per-split tables of one model (ModelSpec.tables)
    # static: whether the program holds the vocabulary targets' code; False only where no episode can draw one
    # (a run at share 0, evaluation), which then pays nothing for them (`_with_vocab`)
    vocab_episodes: bool = struct.field(pytree_node=False, default=True)


@struct.dataclass
class EnvState:
    pose: jax.Array  # global pose index
    scene: jax.Array
    slot: jax.Array  # target slot within the room type
    target: jax.Array  # TARGET_INDEX
    t: jax.Array  # actions taken in this episode
    max_steps: jax.Array
    cs_max: jax.Array
    L: jax.Array  # shortest path from the start pose (poses, Done included)
    rewarded: jax.Array  # uint32 bitmask of the target's parent classes already rewarded (hierarchical reward)
    hidden: jax.Array  # bool: the target's own row is hidden in this episode (EnvParams.hide_target)
    shuffle: jax.Array  # int32: 0, rows as they are; else 1 + the episode's row permutation (`row_permutation`)
    vtarget: jax.Array  # int32: -1, the target is `target`; else the input row of the vocabulary class sought


_PARAMS = Recent(4)  # the last few (bank, split, ...) arrays of this process


def make_params(bank: SceneBank, split: Split, partial_reward_scale=1.0, glove_path=None, train=True,
                tables=None, package=None, partial_reward=True, exclude=()) -> EnvParams:
    """Device arrays for a split. `train=False` gives the same params with the slot mask of the test scenes;
    `exclude`: indices of the bank's scenes that reset never draws (holdout_val: the validation scenes).
    `tables(bank, split, glove_path, package)`: a model's own per-split arrays (ModelSpec.tables), kept in
    `extra`; `package`: the scene file the bank was compiled from (None: the packaged one). The arrays of the
    last few calls are kept (slow to build): the experiments of a sweep or of the tests share them."""
    key = (id(bank), split.name, tuple(split.rows), tuple(split.seen), file_key(glove_path), train, tables,
           file_key(package), tuple(exclude))
    hit = _PARAMS.get(key)
    if hit is None or hit[0] is not bank:  # the bank itself is kept in the entry, so its id is not reused
        hit = _PARAMS.put(key, (bank, _build_params(bank, split, glove_path, train, tables, package, exclude)))
    return hit[1].replace(partial_reward_scale=jax.device_put(np.float32(partial_reward_scale)),
                          partial_reward=jax.device_put(np.bool_(partial_reward)))


def _build_params(bank: SceneBank, split: Split, glove_path, train, tables, package, exclude) -> EnvParams:
    cos = cosine_matrix(glove_path)[list(split.rows)]
    row_of_vocab = -np.ones(102, np.int32)
    row_of_vocab[list(split.rows)] = np.arange(len(split.rows))
    seen = np.array([[t >= 0 and TARGETS[t] in split.seen for t in row] for row in np.asarray(bank.target_id)])
    slot_ok = seen & np.asarray(bank.target_ok)
    usable = slot_ok.any(1) & (np.asarray(bank.is_train) == train)
    usable[list(exclude)] = False
    if not usable.any():
        raise UserError(f"no {'training' if train else 'test'} scene has a seen target of split {split.name} that can "
                        f"be found")
    per_room = [np.flatnonzero(usable & (np.asarray(bank.room) == r)) for r in range(len(ROOM_TYPES))]
    room_scenes = np.zeros((len(ROOM_TYPES), max(max(len(i) for i in per_room), 1)), np.int32)
    counts = np.zeros(len(ROOM_TYPES), np.int32)
    for r, idx in enumerate(per_room):
        room_scenes[r, :len(idx)] = idx
        counts[r] = len(idx)
    # Invert the per-pose detection lists once so that building an observation is one gather of a 4-float
    # row per input row (a one-hot matmul or a scatter is several times slower on the CPU).
    det_class = np.asarray(bank.det_class)
    P, K = det_class.shape
    pose, slot = np.nonzero(det_class >= 0)
    rows = row_of_vocab[det_class[pose, slot]]
    keep = rows >= 0
    row_slot = np.full((P, len(split.rows)), K, np.int8)
    row_slot[pose[keep], rows[keep]] = slot[keep]
    slot_feat = np.zeros((P, K + 1, 4), np.float32)
    slot_feat[:, :K, 0] = det_class >= 0
    slot_feat[:, :K, 1:] = np.asarray(bank.det_feat)
    # The same detections as one compact list (pose-major, slot order) for the CPU kernel: 2.3 per pose on
    # average, so a pose's detections share a cache line or two instead of a 352-byte dense block.
    det_offset = np.zeros(P + 1, np.int32)
    np.cumsum(np.bincount(pose[keep], minlength=P), out=det_offset[1:])
    det_row = rows[keep].astype(np.int8)
    det_feat = slot_feat[pose[keep], slot[keep]]
    obs_template = np.zeros((cos.shape[1], len(split.rows), 5), np.float32)
    obs_template[:, :, 4] = cos.T
    # The partial reward's CS_max of a pose's view, per target (Algorithm 1): a lookup instead of K gathers.
    cs_max = view_cs_max(row_of_vocab[det_class], cos)
    # An episode with its target's row hidden sees that row as nothing, so its own sightings earn nothing.
    target_row = row_of_vocab[[VOCAB_INDEX[t] for t in TARGETS]].astype(np.int32)
    cos_hidden = cos.copy()
    own = np.flatnonzero(target_row >= 0)
    cos_hidden[target_row[own], own] = 0.0
    cs_max_hidden = view_cs_max(row_of_vocab[det_class], cos_hidden)
    hidden_cs = hidden_row_cs(cos, target_row)
    words = class_matrix([VOCAB[r] for r in split.rows], glove_path)
    words = words / np.linalg.norm(words, axis=1, keepdims=True)
    row_cos_t = (words @ words.T).astype(np.float32)
    vocab_rows, vocab_count = vocab_target_rows(bank, split, row_slot, K)
    # device_put, not jnp.asarray: that converts each new shape with a compiled program (26 here, a second)
    dev = jax.device_put
    return EnvParams(bank=dev(bank), cos=dev(cos), cos_t=dev(np.ascontiguousarray(cos.T)),
                     row_of_vocab=dev(row_of_vocab), row_slot=dev(row_slot), slot_feat=dev(slot_feat),
                     det_offset=dev(det_offset), det_row=dev(det_row), det_feat=dev(det_feat),
                     obs_template=dev(obs_template),
                     cs_max=dev(cs_max), cs_max_hidden=dev(cs_max_hidden), target_row=dev(target_row),
                     hidden_cs=dev(hidden_cs),
                     room_scenes=dev(room_scenes),
                     room_num_scenes=dev(counts), slot_ok=dev(slot_ok),
                     room_ids=dev(np.pad(np.flatnonzero(counts), (0, len(ROOM_TYPES) - int((counts > 0).sum())))
                                  .astype(np.int32)),
                     num_rooms=dev(np.int32((counts > 0).sum())),
                     partial_reward_scale=dev(np.float32(1.0)), partial_reward=dev(np.bool_(True)),
                     hide_target=dev(np.float32(0.0)), hidden_partial_reward=dev(np.bool_(True)),
                     shuffle_rows=dev(np.float32(0.0)), failed_done_reward=dev(np.float32(0.0)),
                     vocab_targets=dev(np.float32(0.0)), row_cos_t=dev(row_cos_t),
                     row_hidden_cs=dev(hidden_row_cs(row_cos_t.T, np.arange(len(split.rows)))),
                     vocab_rows=dev(vocab_rows), vocab_count=dev(vocab_count),
                     extra=dev(tables(bank, split, glove_path, package)) if tables else {})


def vocab_target_rows(bank: SceneBank, split: Split, row_slot: np.ndarray, K: int):
    """(S, V) int32 and (S,): per scene, the kept rows whose class can be a vocabulary target there: not one of
    the 22 targets, visible from some pose of the scene, and from no larger share of its poses than the 22
    targets are at most in the training scenes (about a quarter), so that a table or a counter top seen from
    everywhere does not teach a Done anywhere."""
    offsets, counts = np.asarray(bank.pose_offset), np.asarray(bank.num_poses)
    frac = np.add.reduceat(row_slot < K, offsets, axis=0) / counts[:, None]  # (S, rows)
    bits = (np.asarray(bank.success)[:, None] >> np.arange(len(TARGETS))) & 1
    target_frac = np.add.reduceat(bits, offsets, axis=0) / counts[:, None]  # (S, 22)
    cap = target_frac[np.asarray(bank.is_train)].max()
    not_target = ~np.isin(np.asarray(split.rows), [VOCAB_INDEX[t] for t in TARGETS])
    ok = (frac > 0) & (frac <= cap) & not_target
    count = ok.sum(1).astype(np.int32)
    rows = np.zeros((len(ok), max(int(count.max()), 1)), np.int32)
    for s in range(len(ok)):
        rows[s, :count[s]] = np.flatnonzero(ok[s])
    return rows, count


def hidden_row_cs(cos: np.ndarray, own_rows: np.ndarray) -> np.ndarray:
    """(T,) the CS each target's hidden row shows: the median of the other rows' CS to that target, so that the
    row reads as an ordinary class that is not in view."""
    out = np.zeros(cos.shape[1], np.float32)
    for t, r in enumerate(own_rows):
        out[t] = np.median(np.delete(cos[:, t], r) if r >= 0 else cos[:, t])
    return out


def view_cs_max(row_at: np.ndarray, cos: np.ndarray) -> np.ndarray:
    """(P, T) the partial reward's CS_max of each pose's view per target: row_at (P, K) the input row of each
    detection slot, -1 where removed or padded (a pad counts as CS 0); cos (rows, T)."""
    # A pose with a padded or removed slot counts CS 0; then a running max over the slots, each over the poses
    # that have a kept row there (2.3 of the 21 slots on average: 5x faster than over every pose).
    cs_max = np.where((row_at < 0).any(1)[:, None], np.float32(0), np.float32(-np.inf)) * np.ones(
        cos.shape[1], np.float32)
    for k in range(row_at.shape[1]):
        idx = np.flatnonzero(row_at[:, k] >= 0)
        cs_max[idx] = np.maximum(cs_max[idx], cos[row_at[idx, k]])
    return cs_max


def use_kernel(cfg: EnvConfig) -> bool:
    """Whether observations go through the CPU kernel (static: decided when a function is traced)."""
    if cfg.observe not in OBSERVE_IMPLS:
        raise UserError(f"observe={cfg.observe!r}: must be one of {', '.join(OBSERVE_IMPLS)}")
    if cfg.observe == "xla":
        return False
    if jax.default_backend() != "cpu":
        if cfg.observe == "kernel":
            raise UserError(f"observe=kernel: the kernel runs on the CPU, this backend is {jax.default_backend()}")
        return False
    reason = kernels.unavailable_reason()
    if reason and cfg.observe == "kernel":
        raise UserError(f"observe=kernel: the observation kernel is unavailable ({reason})")
    if reason:
        kernels.warn_unavailable(reason)
    return reason is None


def observe(params: EnvParams, pose, target, kernel: bool = False):
    """(num_rows, 5) [v, xc, yc, area, CS] for one pose; rows of invisible classes are [0, 0, 0, 0, CS].
    `kernel`: through the CPU kernel (kernels.py), same bits; else one XLA gather of a 4-float row per row."""
    if kernel:
        return kernels.observe(pose, target, params.det_offset, params.det_row, params.det_feat,
                               params.obs_template)
    det = params.slot_feat[pose][params.row_slot[pose].astype(jnp.int32)]  # (n, 4)
    return jnp.concatenate([det, params.cos_t[target][:, None]], -1)


def rows_observation(cfg: EnvConfig, params: EnvParams, pose, target):
    """SSNet's (and MJOLNIR-o's) input: `observe` through the kernel where the config allows it."""
    return observe(params, pose, target, use_kernel(cfg))


def visible_cs_max(params: EnvParams, pose, target, hidden=False):
    """The largest cosine similarity to the target among the visible vocabulary rows (0 if none); `hidden`:
    without the target's own row."""
    return jnp.where(hidden, params.cs_max_hidden[pose, target], params.cs_max[pose, target])


def _row_visible(params: EnvParams, pose, row=None):
    """(num_rows,) bool: each kept row's class is detected from the pose (or one row's, `row`): its detection
    slot is not K, the empty one."""
    slot = params.row_slot[pose] if row is None else params.row_slot[pose, row]
    return slot < params.slot_feat.shape[1] - 1


def _with_vocab(params: EnvParams, fn, x):
    """fn(x) in a program with vocabulary targets (`EnvParams.vocab_episodes`), else x; fn(x) is x to the bit in
    an episode without one (vtarget -1). A static switch, not a lax.cond on the traced share: XLA hoists such a
    branch out of the rollout loop, and the hoisted branch copies the 27 MB row table at every update
    (docs/performance.md, "Environment: the observation kernel")."""
    return fn(x) if params.vocab_episodes else x


def vocab_cs_max(params: EnvParams, pose, vtarget, hidden=False):
    """`visible_cs_max` for a vocabulary target (input row `vtarget`): from the pose's detections, as that
    episode's target has no per-pose table."""
    own = (jnp.arange(params.row_cos_t.shape[0]) == vtarget) & hidden
    cs = jnp.where(_row_visible(params, pose) & ~own, params.row_cos_t[jnp.maximum(vtarget, 0)], 0.0)
    return jnp.max(cs, initial=0.0)


def semantic_reward(params: EnvParams, state: EnvState, nxt):
    """Algorithm 1's partial reward: a visible row whose CS to the target beats the episode's CS_max gives
    scale * CS and raises CS_max. Returns (gain, reward where gain, the state after a gain)."""
    cs = visible_cs_max(params, nxt, state.target, state.hidden)
    cs = _with_vocab(params, lambda cs: jnp.where(state.vtarget >= 0, vocab_cs_max(
        params, nxt, state.vtarget, state.hidden), cs), cs)
    gain = cs > state.cs_max
    return gain, params.partial_reward_scale * cs, state.replace(cs_max=jnp.where(gain, cs, state.cs_max))


def _observation(cfg: EnvConfig):
    return cfg.observation or rows_observation


def observe_state(cfg: EnvConfig, params: EnvParams, state: EnvState):
    """What the agent sees in `state`: the config's observation; for row observations in an episode whose
    target is hidden, the target's own row reads as an ordinary class out of view, [0, 0, 0, 0, hidden_cs]: an
    unseen target's row is absent, and a row of zeros would be a mark that unseen inputs lack."""
    fn = _observation(cfg)
    obs = fn(cfg, params, state.pose, state.target)
    if fn is not rows_observation:
        return obs
    own_row, hidden_cs = params.target_row[state.target], params.hidden_cs[state.target]

    def vocab(args):  # a vocabulary target's CS column replaces the 22 targets' (vocab_targets)
        obs, own_row, hidden_cs = args
        is_vocab, vt = state.vtarget >= 0, jnp.maximum(state.vtarget, 0)
        return (obs.at[:, -1].set(jnp.where(is_vocab, params.row_cos_t[vt], obs[:, -1])),
                jnp.where(is_vocab, vt, own_row), jnp.where(is_vocab, params.row_hidden_cs[vt], hidden_cs))

    obs, own_row, hidden_cs = _with_vocab(params, vocab, (obs, own_row, hidden_cs))
    own = (jnp.arange(obs.shape[0]) == own_row) & state.hidden
    row = jnp.zeros(obs.shape[1], obs.dtype).at[-1].set(hidden_cs)
    obs = jnp.where(own[:, None], row, obs)

    def shuffled(obs):  # a select per episode: one that is not shuffled sees its rows to the bit
        return jnp.where(state.shuffle > 0, obs[row_permutation(obs.shape[0], state.shuffle)], obs)

    # a branch on the run's share, so that a run without shuffling pays no gather (the environment loop 1.4-1.8x
    # slower with it); in a sweep, whose shares are batched, it becomes a select of both sides
    return jax.lax.cond(params.shuffle_rows > 0, shuffled, lambda obs: obs, obs)


def row_units(n: int) -> np.ndarray:
    """The multipliers a of the row permutations i -> (a i + b) mod n: the units modulo n (gcd(a, n) = 1)."""
    return np.array([a for a in range(1, n) if np.gcd(a, n) == 1] or [1], np.int32)


def row_permutation(n: int, shuffle):
    """(n,) the input row that row i of a shuffled episode shows: (a i + b) mod n, with b and a unit a drawn per
    episode (`shuffle` = 1 + a's index x n + b). An affine family rather than a uniform draw of n! orders: it
    puts every class at every position with equal chance (b is uniform), which is what stops the weights from
    reading a class off its position, and it costs no sort at the reset that runs at every step."""
    units = row_units(n)
    code = jnp.maximum(shuffle, 1) - 1
    a, b = jnp.asarray(units)[code // n], code % n
    return (a * jnp.arange(n, dtype=jnp.int32) + b) % n


def target_visible(params: EnvParams, pose, target):
    return (params.bank.success[pose] >> target) & 1 == 1


def sought_visible(params: EnvParams, state: EnvState):
    """Whether the episode's target is in view: the 22 targets' success test, or a vocabulary target's detection
    (the same test at the default 1.5 m, which vocab_targets requires)."""
    vt = jnp.maximum(state.vtarget, 0)
    return _with_vocab(params, lambda seen: jnp.where(state.vtarget >= 0, _row_visible(params, state.pose, vt), seen),
                       target_visible(params, state.pose, state.target))


def start_state(params: EnvParams, scene, slot, pos, rot, max_steps):
    pose = params.bank.pose_offset[scene] + pose_index(pos, rot, 0)
    return EnvState(pose=pose, scene=scene, slot=slot, target=params.bank.target_id[scene, slot],
                    t=jnp.zeros((), jnp.int32), max_steps=jnp.asarray(max_steps, jnp.int32),
                    cs_max=jnp.zeros((), jnp.float32), L=params.bank.L[pose, slot], rewarded=jnp.zeros((), jnp.uint32),
                    hidden=jnp.zeros((), bool), shuffle=jnp.zeros((), jnp.int32), vtarget=-jnp.ones((), jnp.int32))


def uniform_index(word, n):
    """floor(word * n / 2^32) for uint32 words and n < 2^16, exactly (a 32 x 16-bit multiply-high in uint32
    arithmetic): a uniform index in [0, n) with a bias below n / 2^32."""
    n = jnp.asarray(n).astype(jnp.uint32)
    hi, lo = word >> 16, word & 0xFFFF
    return ((hi * n + ((lo * n) >> 16)) >> 16).astype(jnp.int32)


RESET_WORDS = 4  # random uint32 words that draw one episode


def _mix32(x):
    """A 32-bit integer finaliser with full avalanche (the "lowbias32" constants of C. Wellons' hash survey)."""
    x = (x ^ (x >> 16)) * jnp.uint32(0x7FEB352D)
    x = (x ^ (x >> 15)) * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def random_words(key, shape):
    """uint32 random words of `shape`: one 64-bit seed from `key` (threefry), then a counter-based hash of it
    (two rounds of `_mix32` over each word's index) in a single fused elementwise pass. Drawing every step's
    auto-reset words with threefry itself took 40% of an environment step on the CPU (its rounds run as a
    loop of small kernels). Like threefry, this is pure integer arithmetic: the same key gives the same words
    on every backend."""
    return hash_words(jax.random.bits(key, (2,), jnp.uint32), shape)


def hash_words(seed, shape):
    """`random_words` from its (2,) uint32 seed: a loop that draws every step's seeds before it starts (one
    threefry call for all of them) runs no threefry inside."""
    counter = jnp.arange(np.prod(shape, dtype=int), dtype=jnp.uint32).reshape(shape)
    return _mix32(_mix32(counter + seed[0]) ^ seed[1])


def reset_words(key, num_envs: int):
    """The randomness of `num_envs` episode draws, (num_envs, RESET_WORDS) uint32 (see `random_words`)."""
    return random_words(key, (num_envs, RESET_WORDS))


def reset(cfg: EnvConfig, params: EnvParams, key):
    """Draw a training episode (see the module docstring)."""
    return reset_from_words(cfg, params, jax.random.bits(key, (RESET_WORDS,), jnp.uint32))


def _drawn_with(word, share):
    """True with probability `share` for a uniform uint32 word (its top 24 bits as a float in [0, 1))."""
    return (word >> 8).astype(jnp.float32) * (1.0 / (1 << 24)) < share


def reset_from_words(cfg: EnvConfig, params: EnvParams, w):
    """`reset` from RESET_WORDS random words: no key splits, as this runs for every environment at every step
    (auto-reset by select). Each choice is uniform (`uniform_index`)."""
    room = params.room_ids[uniform_index(w[0], params.num_rooms)]
    rot = (w[0] % NUM_ROT).astype(jnp.int32)  # the low bits; the room took the high ones
    scene = params.room_scenes[room, uniform_index(w[1], params.room_num_scenes[room])]
    ok = params.slot_ok[scene]
    nth = uniform_index(w[2], ok.sum())  # the nth usable target slot
    slot = jnp.argmax(ok & (jnp.cumsum(ok) == nth + 1))
    pos = uniform_index(w[3], params.bank.num_positions[scene])
    # hidden from a hash of two words the draws above use: no further randomness, so that hide_target=0
    # leaves every episode as it was
    hidden = _drawn_with(_mix32(w[1] ^ w[3]), params.hide_target)
    # the same for the row permutation (shuffle_rows), from two other hashes of the words
    shuffled = _drawn_with(_mix32(w[0] ^ w[2]), params.shuffle_rows)
    n = cfg.num_rows
    perm = uniform_index(_mix32(w[2] ^ w[3] ^ jnp.uint32(0x9E3779B9)), len(row_units(n)) * n)
    shuffle = jnp.where(shuffled, 1 + perm.astype(jnp.int32), 0)
    # a vocabulary target instead of the slot's (vocab_targets), from two more hashes of the words: at share 0 the
    # rest of the draw is what it was
    def vocab(none):
        count = params.vocab_count[scene]
        drawn = _drawn_with(_mix32(w[0] ^ w[1] ^ jnp.uint32(0x85EBCA6B)), params.vocab_targets) & (count > 0)
        return jnp.where(drawn, params.vocab_rows[scene, uniform_index(
            _mix32(w[1] ^ w[2] ^ jnp.uint32(0xC2B2AE35)), count)], none)

    vtarget = _with_vocab(params, vocab, -jnp.ones((), jnp.int32))
    limit = jnp.where(hidden, cfg.hidden_max_steps, cfg.max_steps) if cfg.hidden_max_steps else cfg.max_steps
    state = start_state(params, scene, slot, pos, rot, limit)
    # L is unknown for a vocabulary target (no shortest paths are compiled for it): 0, so its train_SPL counts 0
    state = state.replace(hidden=hidden, shuffle=shuffle, vtarget=vtarget, L=jnp.where(vtarget >= 0, 0, state.L))
    return state, observe_state(cfg, params, state)


def transition(cfg: EnvConfig, params: EnvParams, state: EnvState, action):
    """One action without reset: (next state, reward, terminated, truncated, success). Algorithm 1 of the paper."""
    nxt = params.bank.next_pose[state.pose, action]
    is_done = action == DONE
    success = is_done & sought_visible(params, state)
    gain, value, after = (cfg.partial or semantic_reward)(params, state, nxt)
    gain = gain & params.partial_reward & (params.hidden_partial_reward | ~state.hidden)
    reward = jnp.where(is_done, jnp.where(success, SUCCESS_REWARD, params.failed_done_reward),
                       jnp.where(gain, value, STEP_PENALTY))
    t = state.t + 1
    new = jax.tree.map(lambda a, b: jnp.where(gain, a, b), after, state).replace(pose=nxt, t=t)
    truncated = ~is_done & (t >= state.max_steps)
    return new, reward.astype(jnp.float32), is_done, truncated, success


def step(cfg: EnvConfig, params: EnvParams, state: EnvState, action, words, terminal_obs: bool = False):
    """Step with same-step auto-reset by select. `words`: (RESET_WORDS,) uint32 that draw the next episode if
    this step ends one (`reset_words` makes them for a batch). Returns (state, obs, reward, done, info); info
    holds the finished episode's statistics (valid where done), whether the target was in view before the action
    (in_view: Done would have succeeded) and, with terminal_obs, the pre-reset observation."""
    # A PRNG key passed here would be clamped into 4 words without an error (jnp indexing): refuse it.
    if jnp.shape(words) != (RESET_WORDS,) or jnp.result_type(words) != jnp.uint32:
        raise TypeError(f"env.step takes ({RESET_WORDS},) uint32 reset words (env.reset_words / random_words), "
                        f"not an array of shape {jnp.shape(words)} and type {jnp.result_type(words)}")
    new, reward, terminated, truncated, success = transition(cfg, params, state, action)
    done = terminated | truncated
    fresh, _ = reset_from_words(cfg, params, words)
    state_out = jax.tree.map(lambda a, b: jnp.where(done, a, b), fresh, new)
    obs = observe_state(cfg, params, state_out)
    info = {"terminated": terminated, "truncated": truncated, "success": success,
            "in_view": sought_visible(params, state), "length": new.t,
            "L": new.L, "spl": jnp.where(success, new.L / jnp.maximum(new.L, new.t), 0.0)}
    if terminal_obs:
        info["terminal_obs"] = observe_state(cfg, params, new)
    return state_out, obs, reward, done, info
