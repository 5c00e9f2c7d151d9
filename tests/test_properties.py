"""Property tests of the environment on the real bank: any action sequence keeps every invariant."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from zson_jax import env as E
from zson_jax.embeddings import cosine_matrix
from zson_jax.vocab import parse_split

MAX_STEPS = 30
SCALE = 0.5  # not 1.0, so that the reward's scale is checked


@pytest.fixture(scope="module")
def world(bank):
    b, _ = bank
    split = parse_split("14_8")
    cfg = E.EnvConfig(num_rows=len(split.rows), max_steps=MAX_STEPS)
    p = E.make_params(b, split, partial_reward_scale=SCALE)
    reset = jax.jit(lambda p, k: E.reset(cfg, p, k))  # tables as an argument, as the project's code passes them
    step = jax.jit(lambda p, s, a, w: E.step(cfg, p, s, a, w))
    observe = jax.jit(lambda p, pose, target: E.observe(p, pose, target, kernel=False))
    # A numpy reference of the view's CS_max (Algorithm 1): each detection slot's row CS, 0 for a padded or removed slot.
    cos = cosine_matrix()[list(split.rows)]
    row_of_vocab = -np.ones(102, np.int64)
    row_of_vocab[list(split.rows)] = np.arange(len(split.rows))
    rows = row_of_vocab[np.asarray(b.det_class)]  # det_class -1 pads index entry 101: -1
    return b, p, reset, step, observe, (rows, cos)


def view_cs(ref, pose, target):
    rows, cos = ref
    r = rows[pose]
    return max(float(cos[k, target]) if k >= 0 else 0.0 for k in r)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2 ** 31 - 1), actions=st.lists(st.integers(0, 5), min_size=1, max_size=70))
def test_any_action_sequence_keeps_invariants(world, seed, actions):
    b, p, reset, step, observe, ref = world
    key = jax.random.PRNGKey(seed)
    state, obs = reset(p, key)
    offset, num_poses = np.asarray(b.pose_offset), np.asarray(b.num_poses)
    success_bits, next_pose = np.asarray(b.success), np.asarray(b.next_pose)
    for i, a in enumerate(actions):
        prev = jax.device_get(state)
        words = E.random_words(jax.random.fold_in(key, i), (E.RESET_WORDS,))
        state, obs, reward, done, info = step(p, state, jnp.int32(a), words)
        s, o, r = jax.device_get(state), np.asarray(obs), float(reward)
        sc = int(s.scene)
        assert offset[sc] <= int(s.pose) < offset[sc] + num_poses[sc]  # the pose stays in its scene's graph
        assert int(s.pose) % 2 == 0 or int(s.t) > 0  # episodes start at horizon 0
        assert np.isfinite(o).all() and o.shape == (93, 5)
        np.testing.assert_array_equal(o, np.asarray(observe(p, state.pose, state.target)))  # obs == observe(state)
        assert 1 <= int(info["length"]) <= MAX_STEPS and int(s.t) <= MAX_STEPS
        visible = bool((success_bits[int(prev.pose)] >> int(prev.target)) & 1)
        assert bool(info["success"]) == (a == 5 and visible)
        moved = int(next_pose[int(prev.pose), a])
        cs = view_cs(ref, moved, int(prev.target))
        if a == 5:
            assert bool(done) and bool(info["terminated"]) and r == (5.0 if visible else 0.0)
        elif cs > float(prev.cs_max):
            assert r == pytest.approx(SCALE * cs, abs=1e-6)
        else:
            assert r == pytest.approx(-0.01)
        if bool(done):
            assert int(s.t) == 0 and float(s.cs_max) == 0.0  # auto-reset
        else:
            assert int(s.pose) == moved and int(s.scene) == int(prev.scene) and int(s.target) == int(prev.target)
            assert int(s.t) == int(prev.t) + 1
            assert float(s.cs_max) == pytest.approx(max(float(prev.cs_max), cs), abs=1e-6)


def test_step_refuses_a_prng_key_for_its_reset_words(world):
    b, p, reset, step, *_ = world
    state, _ = reset(p, jax.random.PRNGKey(0))
    with pytest.raises(TypeError, match="reset words"):
        step(p, state, jnp.int32(0), jax.random.PRNGKey(1))
    with pytest.raises(TypeError, match="reset words"):
        step(p, state, jnp.int32(0), jnp.zeros(E.RESET_WORDS, jnp.int32))


def hidden_view_cs(ref, pose, target, own_row):
    """view_cs with the target's own row counting CS 0: what an episode with its row hidden may earn."""
    rows, cos = ref
    return max(float(cos[k, target]) if k >= 0 and k != own_row else 0.0 for k in rows[pose])


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2 ** 31 - 1), actions=st.lists(st.integers(0, 5), min_size=1, max_size=70),
       partial=st.booleans())
def test_hidden_target_episodes(world, seed, actions, partial):
    """hide_target=1: every episode hides its target's own row: the observation is the plain one with that row
    read as a class out of view, [0, 0, 0, 0, the median of the other rows' CS to the target], and its own
    sightings earn no partial reward; with hidden_partial_reward=false no sighting does (only the step
    penalty); success is unchanged."""
    b, p, reset, step, observe, ref = world
    p = p.replace(hide_target=jnp.float32(1.0), hidden_partial_reward=jnp.asarray(partial))
    own_rows = np.asarray(p.target_row)
    key = jax.random.PRNGKey(seed)
    state, obs = reset(p, key)
    success_bits, next_pose = np.asarray(b.success), np.asarray(b.next_pose)
    for i, a in enumerate(actions):
        prev = jax.device_get(state)
        own = own_rows[int(prev.target)]
        assert bool(prev.hidden) and own >= 0  # training targets are seen: their row exists
        plain = np.asarray(observe(p, state.pose, state.target)).copy()
        plain[own] = [0.0, 0.0, 0.0, 0.0, np.median(np.delete(ref[1][:, int(prev.target)], own))]
        np.testing.assert_array_equal(np.asarray(obs), plain)
        words = E.random_words(jax.random.fold_in(key, i), (E.RESET_WORDS,))
        state, obs, reward, done, info = step(p, state, jnp.int32(a), words)
        visible = bool((success_bits[int(prev.pose)] >> int(prev.target)) & 1)
        assert bool(info["success"]) == (a == 5 and visible)
        cs = hidden_view_cs(ref, int(next_pose[int(prev.pose), a]), int(prev.target), own)
        if a != 5 and partial and cs > float(prev.cs_max):
            assert float(reward) == pytest.approx(SCALE * cs, abs=1e-6)
        elif a != 5:
            assert float(reward) == pytest.approx(-0.01)
            assert float(state.cs_max) == (float(prev.cs_max) if not bool(done) else 0.0)


def test_hide_target_share_leaves_the_draws_alone(world):
    """hide_target=p hides about a share p of the episodes, drawn from the reset words without new randomness:
    every other field of the drawn episodes is what hide_target=0 draws; hidden_max_steps changes the hidden
    episodes' step limit alone."""
    b, p, *_ = world
    cfg = E.EnvConfig(num_rows=93, max_steps=MAX_STEPS)
    draw = jax.jit(jax.vmap(lambda p, w: E.reset_from_words(cfg, p, w)[0], in_axes=(None, 0)))
    words = E.reset_words(jax.random.PRNGKey(7), 4000)
    plain = jax.device_get(draw(p, words))
    some = jax.device_get(draw(p.replace(hide_target=jnp.float32(0.3)), words))
    assert not plain.hidden.any() and 0.27 < some.hidden.mean() < 0.33
    for f in ("pose", "scene", "slot", "target", "t", "max_steps", "cs_max", "L", "rewarded"):
        np.testing.assert_array_equal(getattr(plain, f), getattr(some, f))
    # hidden_max_steps gives the hidden episodes, and only them, their own limit; the rest of the draw is the same
    longer = E.EnvConfig(num_rows=93, max_steps=MAX_STEPS, hidden_max_steps=3 * MAX_STEPS)
    draw_longer = jax.jit(jax.vmap(lambda p, w: E.reset_from_words(longer, p, w)[0], in_axes=(None, 0)))
    long = jax.device_get(draw_longer(p.replace(hide_target=jnp.float32(0.3)), words))
    np.testing.assert_array_equal(long.max_steps, np.where(some.hidden, 3 * MAX_STEPS, MAX_STEPS))
    for f in ("pose", "scene", "slot", "target", "t", "cs_max", "L", "rewarded", "hidden"):
        np.testing.assert_array_equal(getattr(long, f), getattr(some, f))


def test_row_permutations_are_permutations():
    """Every code of `row_permutation` at 93 (3 x 31) and 101 (prime) rows is a permutation; b spreads each row
    over every position; code 0 (no shuffle) is the identity."""
    for n in (93, 101):
        codes = jnp.arange(1 + len(E.row_units(n)) * n)
        perms = np.asarray(jax.vmap(lambda c: E.row_permutation(n, c))(codes))
        assert (np.sort(perms, 1) == np.arange(n)).all()
        np.testing.assert_array_equal(perms[0], np.arange(n))
        assert len(np.unique(perms[1:, 0])) == n  # row 0 shows every input row somewhere in the family


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2 ** 31 - 1), actions=st.lists(st.integers(0, 5), min_size=1, max_size=70))
def test_shuffled_row_episodes(world, seed, actions):
    """shuffle_rows=1: every episode sees the plain observation's rows in one permutation of its own, the same
    at every step of the episode, drawn again at each reset (their spread over episodes: the share test below);
    the rewards, success and the state's other fields are those of the unshuffled episode (the same reset
    words)."""
    b, p, reset, step, observe, ref = world
    q = p.replace(shuffle_rows=jnp.float32(1.0))
    key = jax.random.PRNGKey(seed)
    (s_p, _), (s_q, obs) = reset(p, key), reset(q, key)
    code = int(s_q.shuffle)
    for i, a in enumerate(actions):
        assert int(s_q.shuffle) > 0 and int(s_p.shuffle) == 0
        if int(s_q.t) == 0:  # a new episode: its own permutation, kept to its end
            code = int(s_q.shuffle)
        assert int(s_q.shuffle) == code
        perm = np.asarray(E.row_permutation(obs.shape[0], s_q.shuffle))
        plain = np.asarray(observe(p, s_q.pose, s_q.target))
        np.testing.assert_array_equal(np.asarray(obs), plain[perm])
        words = E.random_words(jax.random.fold_in(key, i), (E.RESET_WORDS,))
        s_p, _, r_p, d_p, i_p = step(p, s_p, jnp.int32(a), words)
        s_q, obs, r_q, d_q, i_q = step(q, s_q, jnp.int32(a), words)
        assert (float(r_p), bool(d_p), bool(i_p["success"])) == (float(r_q), bool(d_q), bool(i_q["success"]))
        for f in ("pose", "scene", "slot", "target", "t", "cs_max", "L"):
            np.testing.assert_array_equal(np.asarray(getattr(s_p, f)), np.asarray(getattr(s_q, f)))


def test_shuffle_rows_share_leaves_the_draws_alone(world):
    """shuffle_rows=p shuffles about a share p of the episodes, from the reset words without new randomness,
    independently of hide_target's draw; the permutations vary; shuffle_rows=0 leaves every field as it was."""
    b, p, *_ = world
    cfg = E.EnvConfig(num_rows=93, max_steps=MAX_STEPS)
    draw = jax.jit(jax.vmap(lambda p, w: E.reset_from_words(cfg, p, w)[0], in_axes=(None, 0)))
    words = E.reset_words(jax.random.PRNGKey(7), 4000)
    plain = jax.device_get(draw(p, words))
    some = jax.device_get(draw(p.replace(shuffle_rows=jnp.float32(0.3), hide_target=jnp.float32(0.5)), words))
    assert not plain.shuffle.any() and 0.27 < (some.shuffle > 0).mean() < 0.33
    both = ((some.shuffle > 0) & some.hidden).mean()
    assert abs(both - 0.3 * 0.5) < 0.03  # the two draws independent
    k, m = int((some.shuffle > 0).sum()), len(E.row_units(93)) * 93
    expected = m * (1 - (1 - 1 / m) ** k)  # distinct codes among k uniform draws of m
    assert abs(len(np.unique(some.shuffle[some.shuffle > 0])) - expected) < 0.05 * expected
    for f in ("pose", "scene", "slot", "target", "t", "max_steps", "cs_max", "L", "rewarded"):
        np.testing.assert_array_equal(getattr(plain, f), getattr(some, f))
    # a sweep's members carry their own shares (hp.on: the branch on the share becomes a select): the same episodes
    shares = jnp.asarray([[0.0, 0.0], [0.3, 0.5]], jnp.float32)
    swept = jax.jit(jax.vmap(jax.vmap(lambda sh, w: E.reset_from_words(
        cfg, p.replace(shuffle_rows=sh[0], hide_target=sh[1]), w), in_axes=(None, 0)), in_axes=(0, None)))
    swept_state, swept_obs = jax.device_get(swept(shares, words[:64]))
    alone = jax.jit(jax.vmap(lambda p, w: E.reset_from_words(cfg, p, w), in_axes=(None, 0)))
    for m, (sh, hd) in enumerate(np.asarray(shares)):
        state, obs = jax.device_get(alone(p.replace(shuffle_rows=jnp.float32(sh), hide_target=jnp.float32(hd)),
                                          words[:64]))
        np.testing.assert_array_equal(swept_obs[m], obs)
        np.testing.assert_array_equal(swept_state.shuffle[m], state.shuffle)
    assert (swept_state.shuffle[1] > 0).any()


@pytest.fixture(scope="module")
def vocab_world(world):
    """The 14_8 world's numpy references for vocabulary targets: each kept row's visibility at each pose and the
    rows' cosine similarities to each other, from the word vectors."""
    from zson_jax.embeddings import class_matrix
    from zson_jax.vocab import VOCAB

    b, p, *_ = world
    split = parse_split("14_8")
    vis = np.zeros((len(np.asarray(b.det_class)), len(split.rows)), bool)
    rows, _ = world[-1]
    pose, slot = np.nonzero(rows >= 0)
    vis[pose, rows[pose, slot]] = True
    words = class_matrix([VOCAB[r] for r in split.rows])
    words = words / np.linalg.norm(words, axis=1, keepdims=True)
    return vis, words @ words.T


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2 ** 31 - 1), actions=st.lists(st.integers(0, 5), min_size=1, max_size=70),
       hide=st.booleans())
def test_vocabulary_target_episodes(world, vocab_world, seed, actions, hide):
    """vocab_targets=1: every episode seeks a vocabulary class of its scene's list, not one of the 22: the input's
    CS column is each row's cosine similarity to that class, success is Done with the class detected, the partial
    reward is the best CS in view (without the class's own row where it is hidden, whose row then reads as a class
    out of view)."""
    b, p, reset, step, observe, ref = world
    vis, row_cos = vocab_world
    p = p.replace(vocab_targets=jnp.float32(1.0), hide_target=jnp.float32(float(hide)))
    key = jax.random.PRNGKey(seed)
    state, obs = reset(p, key)
    next_pose = np.asarray(b.next_pose)
    for i, a in enumerate(actions):
        prev = jax.device_get(state)
        vt = int(prev.vtarget)
        assert vt in np.asarray(p.vocab_rows)[int(prev.scene), :int(p.vocab_count[int(prev.scene)])]
        assert bool(prev.hidden) == hide and int(prev.L) == 0
        want = np.asarray(observe(p, state.pose, state.target)).copy()
        want[:, 4] = row_cos[vt]
        if hide:
            want[vt] = [0.0, 0.0, 0.0, 0.0, np.median(np.delete(row_cos[vt], vt))]
        np.testing.assert_allclose(np.asarray(obs), want, atol=1e-6)
        words = E.random_words(jax.random.fold_in(key, i), (E.RESET_WORDS,))
        state, obs, reward, done, info = step(p, state, jnp.int32(a), words)
        assert bool(info["success"]) == (a == 5 and vis[int(prev.pose), vt])
        seen = vis[int(next_pose[int(prev.pose), a])].copy()
        seen[vt] &= not hide
        cs = max(0.0, row_cos[vt][seen].max(initial=0.0))
        if a == 5:
            assert float(reward) == (5.0 if vis[int(prev.pose), vt] else 0.0)
        elif cs > float(prev.cs_max) + 1e-5:
            assert float(reward) == pytest.approx(SCALE * cs, abs=1e-5)
        else:  # the same view's best, or less: no gain
            assert float(reward) == pytest.approx(-0.01)


def test_vocabulary_targets_share_and_lists(world, vocab_world):
    """vocab_targets=p gives about a share p of the episodes a vocabulary target, from the reset words without new
    randomness (the other fields as at p=0, L set to 0); the scenes' lists hold classes of the vocabulary that
    are not targets, are detected somewhere in the scene, and from no more of its poses than the 22 targets are
    at most; several of them per training scene. A seen target's detection is its success test (at 1.5 m), which
    a vocabulary target's success reuses."""
    from zson_jax.vocab import TARGETS, VOCAB

    b, p, *_ = world
    vis, _ = vocab_world
    split = parse_split("14_8")
    cfg = E.EnvConfig(num_rows=93, max_steps=MAX_STEPS)
    draw = jax.jit(jax.vmap(lambda p, w: E.reset_from_words(cfg, p, w)[0], in_axes=(None, 0)))
    words = E.reset_words(jax.random.PRNGKey(7), 4000)
    half = p.replace(hide_target=jnp.float32(0.5))
    plain = jax.device_get(draw(half, words))
    some = jax.device_get(draw(half.replace(vocab_targets=jnp.float32(0.3)), words))
    assert (plain.vtarget == -1).all() and 0.27 < (some.vtarget >= 0).mean() < 0.33
    assert abs(((some.vtarget >= 0) & some.hidden).mean() - 0.3 * 0.5) < 0.03  # the two draws independent
    for f in ("pose", "scene", "slot", "target", "t", "max_steps", "cs_max", "hidden", "shuffle"):
        np.testing.assert_array_equal(getattr(plain, f), getattr(some, f))
    np.testing.assert_array_equal(some.L, np.where(some.vtarget >= 0, 0, plain.L))
    # a sweep's members carry their own shares (the branch on the share becomes a select): the same episodes
    swept = jax.jit(jax.vmap(jax.vmap(lambda sh, w: E.reset_from_words(cfg, half.replace(vocab_targets=sh), w),
                                      in_axes=(None, 0)), in_axes=(0, None)))
    swept_state, swept_obs = jax.device_get(swept(jnp.asarray([0.0, 0.3], jnp.float32), words[:64]))
    alone = jax.jit(jax.vmap(lambda p, w: E.reset_from_words(cfg, p, w), in_axes=(None, 0)))
    for m, sh in enumerate((0.0, 0.3)):
        state, obs = jax.device_get(alone(half.replace(vocab_targets=jnp.float32(sh)), words[:64]))
        np.testing.assert_array_equal(swept_obs[m], obs)
        np.testing.assert_array_equal(swept_state.vtarget[m], state.vtarget)
    assert (swept_state.vtarget[1] >= 0).any() and (swept_state.vtarget[0] == -1).all()
    # a run at share 0 leaves the vocabulary code out of its program (EnvParams.vocab_episodes, a static switch):
    # 30 steps of random actions over 64 environments, auto-resets included, the same to the bit as with it
    def walk(p):
        def body(c, w):
            state, _ = c
            state, obs, reward, done, _ = jax.vmap(E.step, in_axes=(None, None, 0, 0, 0))(
                cfg, p, state, E.uniform_index(w[:, 0], 6), w[:, 1:])
            return (state, obs), (reward, done)
        w = E.random_words(jax.random.PRNGKey(3), (30, 64, 1 + E.RESET_WORDS))
        return jax.lax.scan(body, jax.vmap(E.reset_from_words, in_axes=(None, None, 0))(cfg, p, words[:64]), w)

    walk = jax.jit(walk)
    without, with_code = jax.device_get(walk(half.replace(vocab_episodes=False))), jax.device_get(walk(half))
    assert not half.replace(vocab_episodes=False).vocab_episodes and half.vocab_episodes
    chex.assert_trees_all_equal(without, with_code)
    assert without[1][1].any()  # episodes ended and restarted inside the walk
    rows, count = np.asarray(p.vocab_rows), np.asarray(p.vocab_count)
    off, n = np.asarray(b.pose_offset), np.asarray(b.num_poses)
    success = np.asarray(b.success)
    fracs = [((success[o:o + k] >> t) & 1).mean() for o, k, tr in zip(off, n, np.asarray(b.is_train)) if tr
             for t in range(len(TARGETS))]
    for s in np.flatnonzero(np.asarray(b.is_train)):
        names = [VOCAB[split.rows[r]] for r in rows[s, :count[s]]]
        assert len(names) >= 5 and not set(names) & set(TARGETS)
        frac = vis[off[s]:off[s] + n[s], rows[s, :count[s]]].mean(0)
        assert (frac > 0).all() and (frac <= max(fracs)).all()
    for t, name in enumerate(TARGETS):
        if name in split.seen:
            np.testing.assert_array_equal(vis[:, split.rows.index(VOCAB.index(name))], (success >> t) & 1 == 1)
