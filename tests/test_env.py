"""The environment on a hand-made scene, checked against hand-worked cases and numpy references."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import make_scene, obj
from zson_jax import env as E
from zson_jax import geometry as geo
from zson_jax.embeddings import cosine_matrix
from zson_jax.scenes import NUM_HOR, NUM_ROT, UNREACHABLE, build_bank, pose_index
from zson_jax.vocab import TARGET_INDEX, VOCAB_INDEX, parse_split

EYE = geo.EYE_HEIGHT
MOVE, LEFT, RIGHT, UP, DOWN, DONE = range(6)


@pytest.fixture(scope="module")
def tiny():
    """A kitchen corridor x = 0, 0.25, 0.5 (z = 0) with a Toaster ahead in +x (1.25 m from x = 0), a
    Microwave beyond it to the side (1.55 m from x = 0: in reach only from x >= 0.25) and a Mug behind (-x)."""
    objects = [obj("T", "Toaster", [1.25, EYE - 0.1, -0.1], [1.35, EYE + 0.1, 0.1]),
               obj("W", "Microwave", [1.55, EYE - 0.2, 0.3], [1.75, EYE + 0.2, 0.6]),
               obj("M", "Mug", [-0.6, EYE - 0.05, -0.05], [-0.5, EYE + 0.05, 0.05])]
    raw = make_scene(objects, [[0, 0], [0.25, 0], [0.5, 0]])
    bank, _ = build_bank({"FloorPlan1": raw}, scenes=("FloorPlan1",))
    return bank


def params_for(bank, split="18_4", **kw):
    p = E.make_params(bank, parse_split(split), **kw)
    # the only scene is a training scene for sampling purposes
    return p.replace(room_scenes=jnp.zeros((4, 1), jnp.int32), room_num_scenes=jnp.ones(4, jnp.int32))


def state_at(p, pos, rot, hor=0, target="Toaster", max_steps=30):
    slot = list(np.asarray(p.bank.target_id[0])).index(TARGET_INDEX[target])
    s = E.start_state(p, jnp.int32(0), jnp.int32(slot), jnp.int32(pos), jnp.int32(rot), max_steps)
    return s.replace(pose=jnp.int32(pose_index(pos, rot, hor)))


def test_transitions_and_done(tiny):
    cfg = E.EnvConfig(num_rows=101)
    p = params_for(tiny, "normal")
    s = state_at(p, 0, 2)  # x = 0 facing +x
    s1, r, term, trunc, succ = E.transition(cfg, p, s, MOVE)
    assert int(s1.pose) == pose_index(1, 2, 0) and not term and not trunc
    s2, *_ = E.transition(cfg, p, state_at(p, 0, 6), MOVE)  # facing -x: no position there, blocked
    assert int(s2.pose) == pose_index(0, 6, 0)
    s3, *_ = E.transition(cfg, p, s, LEFT)
    assert int(s3.pose) == pose_index(0, 1, 0)
    s4, *_ = E.transition(cfg, p, s, UP)
    assert int(s4.pose) == int(s.pose)
    s5, *_ = E.transition(cfg, p, s, DOWN)
    assert int(s5.pose) == pose_index(0, 2, 1)
    # Done where the Toaster is visible (x = 0.5 facing +x) succeeds with +5; at x = 0 facing -x it fails with 0
    _, r, term, _, succ = E.transition(cfg, p, state_at(p, 2, 2), DONE)
    assert bool(term) and bool(succ) and float(r) == 5.0
    _, r, term, _, succ = E.transition(cfg, p, state_at(p, 0, 6), DONE)
    assert bool(term) and not bool(succ) and float(r) == 0.0
    # failed_done_reward prices the failing Done alone: the success and the other actions' rewards stay
    q = p.replace(failed_done_reward=jnp.float32(-0.5))
    cases = (((2, 2), DONE), ((0, 6), DONE), ((0, 6), LEFT), ((0, 2), MOVE))
    assert [float(E.transition(cfg, q, state_at(q, *at), a)[1]) for at, a in cases] == \
        [5.0, -0.5] + [float(E.transition(cfg, p, state_at(p, *at), a)[1]) for at, a in cases[2:]]


def test_observation_rows_unseen_removal_and_cs(tiny):
    cos = cosine_matrix()
    for split_name, n in (("normal", 101), ("18_4", 97)):
        split = parse_split(split_name)
        p = params_for(tiny, split_name)
        o = np.asarray(E.observe(p, pose_index(2, 2, 0), TARGET_INDEX["Mug"]))
        chex.assert_shape(o, (n, 5))
        rows = list(split.rows)
        np.testing.assert_allclose(o[:, 4], cos[rows, TARGET_INDEX["Mug"]], atol=1e-6)
        visible = {rows[i] for i in np.flatnonzero(o[:, 0])}
        if split_name == "normal":
            assert visible == {VOCAB_INDEX["Toaster"], VOCAB_INDEX["Microwave"]}
        else:  # Toaster is unseen in 18_4: its row is gone although it is in view
            assert VOCAB_INDEX["Toaster"] not in rows and visible == {VOCAB_INDEX["Microwave"]}
        i = rows.index(VOCAB_INDEX["Microwave"])
        # the Microwave's box, worked from its corners: bank detections are what the compiler computed
        lo, hi = np.array([1.55, EYE - 0.2, 0.3]), np.array([1.75, EYE + 0.2, 0.6])
        box = geo.project_boxes(lo, hi, np.array([0.5, EYE, 0.0]), 90.0, 0.0)
        ref = [(box[0] + box[2]) / 600, (box[1] + box[3]) / 600, (box[2] - box[0]) * (box[3] - box[1]) / 9e4]
        np.testing.assert_allclose(o[i, :4], [1.0, *ref], atol=1e-5)
        assert (o[np.flatnonzero(o[:, 0] == 0), :4] == 0).all()


def reference_rewards(p, cos_rows, actions, start_state, partial=True, scale=1.0):
    """Algorithm 1 in plain numpy over a scripted action list (no reset)."""
    nxt, det, succ_mask = (np.asarray(x) for x in (p.bank.next_pose, p.bank.det_class, p.bank.success))
    row_of = np.asarray(p.row_of_vocab)
    pose, target, cs_max, out = int(start_state.pose), int(start_state.target), 0.0, []
    for a in actions:
        if a == DONE:
            out.append(5.0 if (succ_mask[pose] >> target) & 1 else 0.0)
            break
        pose = nxt[pose, a]
        rows = [row_of[c] for c in det[pose] if c >= 0 and row_of[c] >= 0]
        cs = max([cos_rows[r, target] for r in rows], default=0.0)
        if partial and cs > cs_max:
            out.append(scale * cs)
            cs_max = cs
        else:
            out.append(-0.01)
    return out


@pytest.mark.parametrize("partial,scale", [(True, 1.0), (True, 0.1), (False, 1.0)])
def test_reward_algorithm_1(tiny, partial, scale):
    cfg = E.EnvConfig(num_rows=101)
    p = params_for(tiny, "normal", partial_reward_scale=scale).replace(partial_reward=jnp.asarray(partial))
    cos_rows = np.asarray(p.cos)
    # target Mug, behind the start: turn to +x (Toaster in view), step (Microwave in reach too), turn to -x
    # (the Mug comes into view on the 3rd left turn), step to it, Done.
    actions = [RIGHT, RIGHT, MOVE, LEFT, LEFT, LEFT, LEFT, MOVE, DONE]
    s = state_at(p, 0, 0, target="Mug")
    got = []
    for a in actions:
        s, r, term, trunc, succ = E.transition(cfg, p, s, a)
        got.append(float(r))
    ref = reference_rewards(p, cos_rows, actions, state_at(p, 0, 0, target="Mug"), partial, scale)
    np.testing.assert_allclose(got, ref, atol=1e-6)
    c_toaster = cos_rows[VOCAB_INDEX["Toaster"], TARGET_INDEX["Mug"]]
    c_micro = cos_rows[VOCAB_INDEX["Microwave"], TARGET_INDEX["Mug"]]
    if partial:  # CS_max logic: a reward only when something more similar than before comes into view
        assert got[0] == pytest.approx(scale * c_toaster, abs=1e-6)  # at 45 degrees the Toaster is in view
        assert got[1] == pytest.approx(-0.01)
        assert got[2] == pytest.approx(scale * c_micro if c_micro > c_toaster else -0.01, abs=1e-6)
        # the Mug (CS 1) enters the 90 degree view on the 3rd left turn (heading 315, Mug at 45 degrees off)
        assert got[3:5] == pytest.approx([-0.01] * 2) and got[5] == pytest.approx(scale * 1.0)
        assert got[6:8] == pytest.approx([-0.01] * 2)  # the Mug again: CS_max is already 1
    else:
        assert got[:-1] == pytest.approx([-0.01] * (len(actions) - 1))
    assert got[-1] == 5.0


def test_auto_reset_resets_cs_max_and_reports_spl(tiny):
    cfg = E.EnvConfig(num_rows=101, max_steps=8)
    p = params_for(tiny, "normal")
    s = state_at(p, 0, 6, target="Toaster", max_steps=8)  # x = 0 facing -x: the Toaster is behind
    s = s.replace(cs_max=jnp.float32(0.9))
    L = int(s.L)
    assert 2 <= L <= 5  # it must turn (at most four times) before Done
    words = E.random_words(jax.random.PRNGKey(0), (E.RESET_WORDS,))
    for i, a in enumerate((LEFT, RIGHT, RIGHT, RIGHT, RIGHT, RIGHT)):  # a detour of two turns, then round to +x
        s, obs, r, done, info = E.step(cfg, p, s, a, words)
        assert not bool(done)
        if i == 0:
            assert not bool(info["in_view"])  # of the pose before the action: the Toaster behind
    assert int(s.pose) == pose_index(0, 2, 0) and int(s.t) == 6
    old = s
    s, obs, r, done, info = E.step(cfg, p, s, DONE, words, terminal_obs=True)
    assert bool(done) and bool(info["success"]) and bool(info["in_view"]) and int(info["length"]) == 7
    assert int(info["L"]) == L
    assert float(info["spl"]) == pytest.approx(L / 7)
    assert int(s.t) == 0 and float(s.cs_max) == 0.0  # the fresh episode starts with CS_max = 0
    # The state and observation after the auto-reset are the fresh episode's; terminal_obs is the old one's view.
    fresh, fresh_obs = E.reset_from_words(cfg, p, words)
    chex.assert_trees_all_equal(s, fresh)
    chex.assert_trees_all_equal(obs, fresh_obs, E.observe(p, fresh.pose, fresh.target))
    chex.assert_trees_all_equal(info["terminal_obs"], E.observe(p, old.pose, old.target))
    chex.assert_shape(obs, (101, 5))
    # truncation at max_steps
    cfg3 = E.EnvConfig(num_rows=101, max_steps=3)
    s = state_at(p, 0, 6, target="Toaster", max_steps=3)
    for i in range(3):
        s, obs, r, done, info = E.step(cfg3, p, s, LEFT if i % 2 else RIGHT, words)
        assert bool(done) == (i == 2)
    assert bool(info["truncated"]) and not bool(info["terminated"]) and float(info["spl"]) == 0.0


def test_L_on_hand_made_scene(tiny):
    p = params_for(tiny, "normal")
    slot = list(np.asarray(p.bank.target_id[0])).index(TARGET_INDEX["Toaster"])
    L = np.asarray(p.bank.L)[:, slot]
    assert L[pose_index(2, 2, 0)] == 1  # sees it: Done only
    succ = (np.asarray(p.bank.success) >> TARGET_INDEX["Toaster"]) & 1 == 1
    nxt = np.asarray(p.bank.next_pose)
    # brute force: forward BFS from every pose
    for start in range(len(nxt)):
        seen, layer, d = {start}, [start], 0
        while layer and not any(succ[i] for i in layer):
            layer = list({int(j) for i in layer for j in nxt[i]} - seen)
            seen |= set(layer)
            d += 1
        assert L[start] == d + 1


def test_sr_and_spl_metrics_against_hand_computation():
    from zson_jax.evaluation import metrics

    split = parse_split("18_4")
    # Seen: L = 4, 5, 1, 8, 5 in Kitchen, Kitchen, LivingRoom, LivingRoom, Bathroom; lengths 4, 10, 5, 8, 7;
    # successes 1, 1, 0, 1, 0 -> SPL 1, 0.5, 0, 1, 0. L>=5 holds episodes 2, 4 and 5 (L = 4 is out, L = 5 in).
    # Unseen: two Bedroom episodes, L = 2, 3: none has L >= 5.
    ep = {"group": np.array([1, 1, 1, 1, 1, 0, 0]), "room": np.array([0, 0, 1, 1, 3, 2, 2]),
          "L": np.array([4, 5, 1, 8, 5, 2, 3])}
    res = metrics(ep, np.array([1, 1, 0, 1, 0, 1, 0], bool), np.array([4, 10, 5, 8, 7, 3, 3]), split)
    assert res["seen"]["L>=1"] == {"SR": 60.0, "SPL": 50.0, "episodes": 5}
    assert res["seen"]["L>=5"] == {"SR": 66.67, "SPL": 50.0, "episodes": 3}
    assert res["seen"]["by_room"] == {"Kitchen": {"SR": 100.0, "SPL": 75.0}, "LivingRoom": {"SR": 50.0, "SPL": 50.0},
                                      "Bathroom": {"SR": 0.0, "SPL": 0.0}}
    assert res["unseen"]["L>=1"] == {"SR": 50.0, "SPL": 33.33, "episodes": 2}
    assert res["unseen"]["L>=5"] == {"SR": None, "SPL": None, "episodes": 0}
    assert res["unseen"]["by_room"] == {"Bedroom": {"SR": 50.0, "SPL": 33.33}}
    # a group without episodes is None
    only_seen = {k: v[:5] for k, v in ep.items()}
    assert metrics(only_seen, np.ones(5, bool), np.full(5, 8), split)["unseen"] is None


def test_uniform_index_is_the_exact_multiply_high():
    rng = np.random.default_rng(0)
    words = rng.integers(0, 2 ** 32, 5000, dtype=np.uint64)
    words[:4] = [0, 1, 2 ** 32 - 1, 2 ** 31]
    for n in (1, 4, 6, 7, 19, 1500, 65535):
        got = np.asarray(E.uniform_index(jnp.asarray(words.astype(np.uint32)), n))
        want = (words * n) >> 32  # exact in 64-bit integers
        np.testing.assert_array_equal(got, want.astype(np.int64))
        assert got.min() >= 0 and got.max() < n


def test_random_words_deterministic_and_uniform():
    a = np.asarray(E.random_words(jax.random.PRNGKey(0), (4096, 4)))
    b = np.asarray(E.random_words(jax.random.PRNGKey(0), (4096, 4)))
    c = np.asarray(E.random_words(jax.random.PRNGKey(1), (4096, 4)))
    np.testing.assert_array_equal(a, b)
    assert (a != c).mean() > 0.99
    assert a.dtype == np.uint32 and len(np.unique(a)) > 0.99 * a.size
    # Every bit is set about half the time, and the 16 values of each word's top nibble are equally frequent
    # (chi-square with 15 degrees of freedom, far below its 0.1% point of 37.7 for a sound generator).
    bits = (a[..., None] >> np.arange(32, dtype=np.uint32)) & 1
    assert np.abs(bits.mean((0, 1)) - 0.5).max() < 0.02
    counts = np.bincount((a >> 28).ravel(), minlength=16)
    expected = a.size / 16
    assert ((counts - expected) ** 2 / expected).sum() < 37.7
    # hash_words is the same draw from a seed made beforehand (the bench's loop draws all seeds at once)
    seed = jax.random.bits(jax.random.PRNGKey(0), (2,), jnp.uint32)
    np.testing.assert_array_equal(np.asarray(E.hash_words(seed, (4096, 4))), a)


def test_reset_draws_only_usable_episodes_uniformly(bank):
    """Training resets on the real bank, against the split and the scene lists (not the code's own tables): a
    training scene of the room, a seen target of the room that can be found there, a valid start at horizon 0;
    room, scene, target, position and rotation each uniform."""
    from zson_jax.vocab import ROOM_TYPES, TARGETS, TARGETS_BY_ROOM, TRAIN_SCENES

    b, info = bank
    for name in ("14_8", "18_4", "normal", "Toaster,Pillow,Mirror"):  # every split, and a custom one
        split = parse_split(name)
        p = E.make_params(b, split)
        cfg = E.EnvConfig(num_rows=len(split.rows))
        n = 40000
        draw = jax.jit(jax.vmap(lambda p, w: E.reset_from_words(cfg, p, w), in_axes=(None, 0)))  # tables as an argument
        states, _ = draw(p, E.reset_words(jax.random.PRNGKey(3), n))
        scene, target = np.asarray(states.scene), np.asarray(states.target)
        names = np.array(info["scenes"])[scene]
        assert np.isin(names, TRAIN_SCENES).all()
        assert all(TARGETS[t] in split.seen for t in np.unique(target))
        rooms = np.asarray(b.room)[scene]
        for r, room in enumerate(ROOM_TYPES):
            assert set(TARGETS[t] for t in np.unique(target[rooms == r])) <= set(TARGETS_BY_ROOM[room])
        pose = np.asarray(states.pose)
        assert (pose % NUM_HOR == 0).all()  # horizon 0
        L = np.asarray(states.L)  # the target can be found from the start: a finite shortest path
        assert (L >= 1).all() and (L < UNREACHABLE).all()
        assert np.abs(np.bincount(rooms, minlength=4) / n - 0.25).max() < 0.015
        rot = (pose // NUM_HOR) % NUM_ROT
        assert np.abs(np.bincount(rot, minlength=NUM_ROT) / n - 1 / NUM_ROT).max() < 0.01
        # Within a room, every usable training scene (one with a seen target of the room) equally often.
        for r, room in enumerate(ROOM_TYPES):
            usable = [i for i, s in enumerate(info["scenes"]) if s in TRAIN_SCENES and np.asarray(b.room)[i] == r
                      and any(t >= 0 and TARGETS[t] in split.seen and ok
                              for t, ok in zip(np.asarray(b.target_id)[i], np.asarray(b.target_ok)[i]))]
            counts = np.bincount(scene[rooms == r], minlength=len(info["scenes"]))
            assert set(np.flatnonzero(counts)) == set(usable)
            assert counts[usable].min() > 0.8 * counts[usable].mean()
        # Within one scene, the usable target slots and the start positions are drawn equally often.
        s0 = np.bincount(scene).argmax()
        in_s0 = scene == s0
        slot_counts = np.bincount(np.asarray(states.slot)[in_s0], minlength=6)
        found = [k for k, t in enumerate(np.asarray(b.target_id)[s0])
                 if t >= 0 and TARGETS[t] in split.seen and np.asarray(b.target_ok)[s0, k]]
        assert set(np.flatnonzero(slot_counts)) == set(found)
        assert slot_counts[found].min() > 0.8 * slot_counts[found].mean()
        pos = (pose[in_s0] - np.asarray(b.pose_offset)[s0]) // (NUM_ROT * NUM_HOR)
        npos = int(np.asarray(b.num_positions)[s0])
        assert pos.min() >= 0 and pos.max() < npos
        # chi-square of the positions against uniform, below its 0.1% point (about dof + 4.5 sqrt(dof))
        c = np.bincount(pos, minlength=npos)
        chi2 = ((c - in_s0.sum() / npos) ** 2 / (in_s0.sum() / npos)).sum()
        assert chi2 < (npos - 1) + 4.5 * np.sqrt(2 * (npos - 1))
        # The choices are independent: the start position does not depend on the target slot, nor the rotation
        # on the room (draws that shared a random word would tie them).
        for k in found:
            assert abs(pos[np.asarray(states.slot)[in_s0] == k].mean() / (npos - 1) - 0.5) < 0.08
        for r in range(len(ROOM_TYPES)):
            assert np.abs(np.bincount(rot[rooms == r], minlength=NUM_ROT) / (rooms == r).sum() - 1 / NUM_ROT).max() < 0.02


def test_holdout_val_trains_on_the_other_training_scenes_only(bank):
    """holdout_val=true: resets draw every usable training scene but the validation ones (vocab.VAL_SCENES), so
    that scenes=val measures rooms never trained in; off (every run before the key), val's scenes are drawn too."""
    from zson_jax.config import TrainConfig, from_saved, parse_overrides
    from zson_jax.run import Experiment
    from zson_jax.vocab import TRAIN_SCENES, VAL_SCENES

    b, info = bank
    ex = Experiment(parse_overrides(TrainConfig, ["split=18_4", "holdout_val=true"]), bank)
    n = 20000
    draw = jax.jit(jax.vmap(lambda p, w: E.reset_from_words(ex.env_cfg, p, w), in_axes=(None, 0)))
    states, _ = draw(ex.env_params, E.reset_words(jax.random.PRNGKey(5), n))
    drawn = set(np.array(info["scenes"])[np.asarray(states.scene)])
    full = E.make_params(b, ex.split)
    rs, cnt = np.asarray(full.room_scenes), np.asarray(full.room_num_scenes)
    usable = {info["scenes"][i] for r in range(len(cnt)) for i in rs[r, :cnt[r]]}
    assert len(VAL_SCENES) == 20 and usable & set(VAL_SCENES) and drawn <= set(TRAIN_SCENES)
    assert drawn == usable - set(VAL_SCENES)
    chex.assert_shape(ex.env_params.room_scenes, (4, 15))
    assert from_saved({})["holdout_val"] is False
