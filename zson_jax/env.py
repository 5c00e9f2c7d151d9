"""The navigation environment as pure functions over the scene bank (gymnax style).

`reset` draws a training episode, `step` applies an action with same-step auto-reset by select, and
`observe` builds the SSNet input: the detection rows of the split's vocabulary (unseen classes removed)
with the cosine similarity of each row's class to the target as a 5th column. The previous action's
probabilities, the other part of SSNet's input, belong to the agent and live in the rollout carry.

Training episodes (SPEC section 5; our choices where it is silent): a room type uniformly; a training scene
of that room uniformly among those with at least one seen target that can be found; a target uniformly among
the split's seen targets of the room whose success is reachable in that scene; a start position uniformly
among the scene's positions, a rotation uniformly of the 8, horizon 0. Start poses that already see the
target (L = 1) are kept, as in the released code.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from zson_jax.embeddings import cosine_matrix
from zson_jax.scenes import DONE, NUM_HOR, NUM_ROT, SceneBank
from zson_jax.vocab import ROOM_TYPES, TARGETS, Split

STEP_PENALTY = -0.01
SUCCESS_REWARD = 5.0


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static settings: they fix shapes or code paths."""

    num_rows: int  # detection rows after unseen removal (97, 93, 101, ...)
    max_steps: int = 30  # training episode limit
    partial_reward: bool = True


@struct.dataclass
class EnvParams:
    bank: SceneBank
    cos: jax.Array  # (num_rows, 22) cosine similarity of each kept vocabulary row to each target
    row_of_vocab: jax.Array  # (102,) row of each vocabulary class, -1 if removed; entry 101 (= index -1) pads
    row_slot: jax.Array  # (N, num_rows) int8: detection slot k of each kept row at each pose, -1 if not visible
    room_scenes: jax.Array  # (4, 20) training scenes of each room type usable for training, padded
    room_num_scenes: jax.Array  # (4,)
    slot_ok: jax.Array  # (S, 6) bool: slot is a seen target whose success is reachable
    partial_reward_scale: jax.Array  # () float, traced so that sweeps can vary it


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


def make_params(bank: SceneBank, split: Split, partial_reward_scale=1.0, glove_path=None, train=True) -> EnvParams:
    """Device arrays for a split. `train=False` gives the same params with the slot mask of the test scenes."""
    cos = cosine_matrix(glove_path)[list(split.rows)]
    row_of_vocab = -np.ones(102, np.int32)
    row_of_vocab[list(split.rows)] = np.arange(len(split.rows))
    seen = np.array([[t >= 0 and TARGETS[t] in split.seen for t in row] for row in np.asarray(bank.target_id)])
    slot_ok = seen & np.asarray(bank.target_ok)
    usable = slot_ok.any(1) & (np.asarray(bank.is_train) == train)
    room_scenes = np.zeros((len(ROOM_TYPES), 30), np.int32)
    counts = np.zeros(len(ROOM_TYPES), np.int32)
    for r in range(len(ROOM_TYPES)):
        idx = np.flatnonzero(usable & (np.asarray(bank.room) == r))
        room_scenes[r, :len(idx)] = idx
        counts[r] = len(idx)
    # Invert the per-pose detection lists once so that building an observation is a gather per row
    # (a one-hot matmul or a scatter is several times slower on the CPU).
    det_class = np.asarray(bank.det_class)
    pose, slot = np.nonzero(det_class >= 0)
    rows = row_of_vocab[det_class[pose, slot]]
    keep = rows >= 0
    row_slot = -np.ones((det_class.shape[0], len(split.rows)), np.int8)
    row_slot[pose[keep], rows[keep]] = slot[keep]
    return EnvParams(bank=jax.tree.map(jnp.asarray, bank), cos=jnp.asarray(cos),
                     row_of_vocab=jnp.asarray(row_of_vocab), row_slot=jnp.asarray(row_slot), room_scenes=jnp.asarray(room_scenes[:, :counts.max()]),
                     room_num_scenes=jnp.asarray(counts), slot_ok=jnp.asarray(slot_ok),
                     partial_reward_scale=jnp.asarray(partial_reward_scale, jnp.float32))


def observe(params: EnvParams, pose, target):
    """(num_rows, 5) [v, xc, yc, area, CS] for one pose; rows of invisible classes are [0, 0, 0, 0, CS]."""
    slot = params.row_slot[pose].astype(jnp.int32)  # (n,), -1: not visible
    seen = slot >= 0
    feat = jnp.where(seen[:, None], params.bank.det_feat[pose][jnp.maximum(slot, 0)], 0.0)  # (n, 3)
    return jnp.concatenate([seen[:, None].astype(jnp.float32), feat, params.cos[:, target][:, None]], -1)


def visible_cs_max(params: EnvParams, pose, target):
    """The largest cosine similarity to the target among the visible vocabulary rows (0 if none)."""
    rows = params.row_of_vocab[params.bank.det_class[pose]]
    cs = params.cos[jnp.maximum(rows, 0), target]
    return jnp.max(jnp.where(rows >= 0, cs, 0.0))


def target_visible(params: EnvParams, pose, target):
    return (params.bank.success[pose] >> target) & 1 == 1


def start_state(params: EnvParams, scene, slot, pos, rot, max_steps):
    pose = params.bank.pose_offset[scene] + (pos * NUM_ROT + rot) * NUM_HOR
    return EnvState(pose=pose, scene=scene, slot=slot, target=params.bank.target_id[scene, slot],
                    t=jnp.zeros((), jnp.int32), max_steps=jnp.asarray(max_steps, jnp.int32),
                    cs_max=jnp.zeros((), jnp.float32), L=params.bank.L[pose, slot])


def reset(cfg: EnvConfig, params: EnvParams, key):
    """Draw a training episode (see the module docstring)."""
    k_room, k_scene, k_slot, k_pos, k_rot = jax.random.split(key, 5)
    room = jax.random.randint(k_room, (), 0, len(ROOM_TYPES))
    scene = params.room_scenes[room, jax.random.randint(k_scene, (), 0, params.room_num_scenes[room])]
    slot = jax.random.categorical(k_slot, jnp.where(params.slot_ok[scene], 0.0, -jnp.inf))
    pos = jax.random.randint(k_pos, (), 0, params.bank.num_positions[scene])
    rot = jax.random.randint(k_rot, (), 0, NUM_ROT)
    state = start_state(params, scene, slot, pos, rot, cfg.max_steps)
    return state, observe(params, state.pose, state.target)


def transition(cfg: EnvConfig, params: EnvParams, state: EnvState, action):
    """One action without reset: (next state, reward, terminated, truncated, success). Algorithm 1 of the paper."""
    nxt = params.bank.next_pose[state.pose, action]
    is_done = action == DONE
    success = is_done & target_visible(params, state.pose, state.target)
    cs = visible_cs_max(params, nxt, state.target)
    better = (cs > state.cs_max) & cfg.partial_reward
    reward = jnp.where(is_done, jnp.where(success, SUCCESS_REWARD, 0.0),
                       jnp.where(better, params.partial_reward_scale * cs, STEP_PENALTY))
    t = state.t + 1
    new = state.replace(pose=nxt, t=t, cs_max=jnp.where(better, cs, state.cs_max))
    truncated = ~is_done & (t >= state.max_steps)
    return new, reward.astype(jnp.float32), is_done, truncated, success


def step(cfg: EnvConfig, params: EnvParams, state: EnvState, action, key, terminal_obs: bool = False):
    """Step with same-step auto-reset by select. Returns (state, obs, reward, done, info); info holds the
    finished episode's statistics (valid where done) and, with terminal_obs, the pre-reset observation."""
    new, reward, terminated, truncated, success = transition(cfg, params, state, action)
    done = terminated | truncated
    fresh, _ = reset(cfg, params, key)
    state_out = jax.tree.map(lambda a, b: jnp.where(done, a, b), fresh, new)
    obs = observe(params, state_out.pose, state_out.target)
    info = {"terminated": terminated, "truncated": truncated, "success": success, "length": new.t,
            "L": new.L, "spl": jnp.where(success, new.L / jnp.maximum(new.L, new.t), 0.0)}
    if terminal_obs:
        info["terminal_obs"] = observe(params, new.pose, new.target)
    return state_out, obs, reward, done, info
