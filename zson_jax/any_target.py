"""Zero-shot to any object type: evaluation on a class that is not one of the 22 targets
(`python -m zson_jax.evaluate run_dir=DIR target=Microwave [keep_target_row=true]`).

The class becomes a 23rd target: its visibility at every pose of the test scenes (from the compiled detections
for the 101 vocabulary classes, from the scene geometry for the other AI2-THOR types), its shortest paths, its
word vector's cosine similarity to every input row, and a 7th target slot in the bank. Its row of the input,
where it has one, is masked as the split's unseen classes are (never detected; the input keeps its shape)
unless keep_target_row=true, as an open-vocabulary detector would see it. Episodes: per room type where the
class can be found in a test scene, `per_room` episodes drawn as the standard list draws them (scene, start
position and rotation uniformly; at most 100 actions, 200 in living rooms).
"""

from __future__ import annotations

import numpy as np

from zson_jax.embeddings import class_matrix
from zson_jax.env import hidden_row_cs, view_cs_max
from zson_jax.errors import UserError, closest
from zson_jax.evaluation import MAX_STEPS, scene_pool
from zson_jax.scenes import NUM_HOR, NUM_ROT, UNREACHABLE, SceneGeometry, clean_positions, pose_index, \
    shortest_paths, usable_objects
from zson_jax.vocab import ALIASES, ROOM_TYPES, TARGETS, VOCAB, VOCAB_INDEX, vocab_class

NEW = len(TARGETS)  # the class's target index
SLOT = 6  # its target slot (the rooms have at most 6)


def known_types(raw_scenes: dict) -> set[str]:
    return {o.object_type for r in raw_scenes.values() for o in r.objects} | set(VOCAB)


def visibility(name: str, bank, info: dict, raw_scenes: dict, scenes: str = "test", geometry: bool = False):
    """(N,) bool: the class is visible from the pose (the success test of Done), on the scene set's scenes.
    `geometry`: from the scene geometry also for a detection class (a test compares both ways)."""
    types = known_types(raw_scenes)
    if name not in types:
        raise UserError(f"unknown object type {name!r}: not in the scenes' metadata nor the vocabulary"
                        + closest(name, types))
    vis = np.zeros(len(np.asarray(bank.next_pose)), bool)
    pool = scene_pool(bank, scenes)
    c = vocab_class(name)
    offsets, counts = np.asarray(bank.pose_offset), np.asarray(bank.num_poses)
    for s, scene in enumerate(info["scenes"]):
        if not pool[s]:
            continue
        sl = slice(offsets[s], offsets[s] + counts[s])
        if c >= 0 and not geometry:  # a detection class: the compiled detections hold its visibility
            vis[sl] = (np.asarray(bank.det_class)[sl] == c).any(1)
            continue
        raw = usable_objects(raw_scenes[scene])
        mine = [i for i, o in enumerate(raw.objects)
                if o.object_type == name or (c >= 0 and vocab_class(o.object_type) == c)]
        if not mine:
            continue
        positions, _ = clean_positions(raw)
        v, _ = SceneGeometry(raw).visibility(positions)  # (P, 8, 2, O), the compiler's test
        vis[sl] = v[..., mine].any(-1).reshape(-1)
    return vis


def target_params(ex, name: str, keep_row: bool, raw_scenes: dict, scenes: str = "test"):
    """The experiment's EnvParams with `name` as target NEW in slot SLOT of every scene, and the (S,) scenes of
    the set where it can be found from the start poses."""
    bank, split, p = ex.bank, ex.split, ex.env_params
    c = VOCAB_INDEX.get(ALIASES.get(name, name), -1)
    rows = list(split.rows)
    if keep_row and c not in rows:
        why = "an unseen class of the split" if c >= 0 else "not a detection class"
        raise UserError(f"keep_target_row=true: {name} is {why}, so the input has no row to keep")
    vis = visibility(name, bank, ex.info, raw_scenes, scenes)
    nxt = np.asarray(bank.next_pose)
    L = np.full(len(nxt), UNREACHABLE, np.int32)
    offsets, counts = np.asarray(bank.pose_offset), np.asarray(bank.num_poses)
    found = np.zeros(len(offsets), bool)
    for s in np.flatnonzero([vis[o:o + n].any() for o, n in zip(offsets, counts)]):
        o, n = offsets[s], counts[s]
        L[o:o + n] = shortest_paths(nxt[o:o + n] - o, vis[o:o + n, None])[:, 0]
        found[s] = L[o:o + n][np.arange(n) % NUM_HOR == 0].min() < UNREACHABLE
    if not found.any():
        raise UserError(f"{name} cannot be found in any {scenes} scene")
    try:
        vec = class_matrix([name], ex.cfg.glove or None)[0]
    except UserError as e:  # the run's own word vectors: another file would change every row's CS
        raise UserError(f"{e}; target= needs a vector in the word file the run was trained with (glove=)")
    words = class_matrix([VOCAB[r] for r in rows], ex.cfg.glove or None)
    cos = (words @ vec / np.linalg.norm(words, axis=1) / np.linalg.norm(vec)).astype(np.float32)  # (rows,)
    b = p.bank
    bank2 = b.replace(
        success=b.success | (np.asarray(vis, np.int32) << NEW),
        L=np.concatenate([np.asarray(b.L), L[:, None]], 1),
        target_id=np.concatenate([np.asarray(b.target_id), np.full((len(offsets), 1), NEW, np.int32)], 1),
        target_ok=np.concatenate([np.asarray(b.target_ok), found[:, None]], 1))
    cs_max = np.asarray(p.cs_max)
    det_class = np.asarray(bank.det_class)
    new_cs = view_cs_max(np.asarray(p.row_of_vocab)[det_class], cos[:, None])[:, 0]
    template = np.asarray(p.obs_template)
    new_template = np.zeros((1,) + template.shape[1:], np.float32)
    new_template[0, :, 4] = cos
    out = p.replace(bank=bank2, cos=np.concatenate([np.asarray(p.cos), cos[:, None]], 1),
                    cos_t=np.concatenate([np.asarray(p.cos_t), cos[None]], 0),
                    obs_template=np.concatenate([template, new_template], 0),
                    cs_max=np.concatenate([cs_max, new_cs[:, None]], 1))
    # the arrays of hidden-target training episodes, one entry more so that every per-target table has NEW
    own = rows.index(c) if c in rows else -1
    cos_hidden = cos.copy()
    if own >= 0:
        cos_hidden[own] = 0.0
    hidden_cs = view_cs_max(np.asarray(p.row_of_vocab)[det_class], cos_hidden[:, None])[:, 0]
    out = out.replace(target_row=np.concatenate([np.asarray(p.target_row), [own]]).astype(np.int32),
                      cs_max_hidden=np.concatenate([np.asarray(p.cs_max_hidden), hidden_cs[:, None]], 1),
                      hidden_cs=np.concatenate([np.asarray(p.hidden_cs), hidden_row_cs(cos[:, None], [own])]))
    out = out.replace(extra=extend_extra(dict(p.extra), vec))
    if c in rows and not keep_row:  # the class is never detected: its row reads [0, 0, 0, 0, CS] everywhere
        r = rows.index(c)
        row_slot = np.asarray(out.row_slot).copy()
        row_slot[:, r] = det_class.shape[1]
        keep = np.asarray(out.det_row) != r
        det_offset = np.concatenate([[0], np.cumsum(_per_pose(keep, np.asarray(out.det_offset)))]).astype(np.int32)
        out = out.replace(row_slot=row_slot, det_offset=det_offset, det_row=np.asarray(out.det_row)[keep],
                          det_feat=np.asarray(out.det_feat)[keep])
    return out, found


def _per_pose(keep: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Kept detections per pose, from the compact lists' offsets."""
    pose = np.repeat(np.arange(len(offset) - 1), np.diff(offset))
    return np.bincount(pose[keep], minlength=len(offset) - 1)


def extend_extra(extra: dict, vec: np.ndarray) -> dict:
    """A model's per-target tables with a row for the new class (its word vector; MJOLNIR's parent tables: none
    known, so its partial reward never fires, which the evaluation does not use)."""
    if "target_glove" in extra:
        extra["target_glove"] = np.concatenate([np.asarray(extra["target_glove"]), vec[None].astype(np.float32)])
    if "parent_bits" in extra:
        bits = np.asarray(extra["parent_bits"])
        extra["parent_bits"] = np.concatenate([bits, np.zeros((len(bits), 1), bits.dtype)], 1)
        prob = np.asarray(extra["parent_prob"])
        extra["parent_prob"] = np.concatenate([prob, np.zeros((1, prob.shape[1]), prob.dtype)])
    return extra


def episodes(bank, found: np.ndarray, params_L: np.ndarray, per_room: int, seed: int) -> dict:
    """The episode list of the class (one group, index 0), in the layout of evaluation.make_episodes; params_L:
    the class's (N,) shortest paths (target_params' bank.L[:, SLOT])."""
    rng = np.random.default_rng(seed)
    out = []
    for r, room in enumerate(ROOM_TYPES):
        scenes = np.flatnonzero(found & (np.asarray(bank.room) == r))
        for _ in range(per_room if len(scenes) else 0):
            s = rng.choice(scenes)
            out.append((0, r, s, SLOT, rng.integers(bank.num_positions[s]), rng.integers(NUM_ROT), MAX_STEPS[room]))
    a = np.array(out, np.int32).reshape(-1, 7)
    ep = {k: a[:, i] for i, k in enumerate(("group", "room", "scene", "slot", "pos", "rot", "max_steps"))}
    pose = np.asarray(bank.pose_offset)[ep["scene"]] + pose_index(ep["pos"], ep["rot"], 0)
    ep["L"] = np.asarray(params_L)[pose]
    return ep

