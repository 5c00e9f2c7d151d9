"""The model registry and the three trainable models against independent references: parameter counts of the
released PyTorch definitions (counted by hand), MJOLNIR-o's GCN against a numpy version of the released
formula, its hierarchical reward on scripted trajectories, the ZS-Baseline view grid against the visibility
test, one short training run per model."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import randn

from zson_jax import env as E
from zson_jax import learning as Lr
from zson_jax import models, viewgrid
from zson_jax.actions import NUM_ACTIONS
from zson_jax.errors import UserError
from zson_jax.models import mjolnir
from zson_jax.vocab import TARGET_INDEX, VOCAB, VOCAB_INDEX, parse_split

H = 512


def torch_lstm(inputs):
    """nn.LSTMCell(inputs, 512): weight_ih, weight_hh, bias_ih, bias_hh."""
    return 4 * H * inputs + 4 * H * H + 2 * 4 * H


HEADS = (H * 6 + 6) + (H + 1)  # actor_linear, critic_linear
# Ours has one LSTM bias where PyTorch has bias_ih + bias_hh (they only ever appear summed).
ONE_BIAS = 4 * H


def count(params):
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params))


def init_params(name, n, ctx=None, obs=None, shapes_only=False):
    """The model and its initial parameters; with shapes_only, their shapes alone (jax.eval_shape: nothing
    compiled or run, which is all a count needs)."""
    spec = models.get(name)
    net = spec.build(models.ModelOptions(num_rows=n))
    obs = np.zeros((2, n, 5), np.float32) if obs is None else obs
    B = jax.tree.leaves(obs)[0].shape[0]
    init = jax.eval_shape if shapes_only else (lambda f, *a: f(*a))
    return net, init(net.init, jax.random.PRNGKey(0), spec.initial_carry(B), obs,
                     np.zeros((B, NUM_ACTIONS), np.float32), ctx or {})


@pytest.mark.parametrize("n", [97, 93])
def test_ssnet_parameter_count_matches_release(n):
    # SelfAttention_test as released, less its unused modules (embed_action and action_predict_linear are
    # never called in forward): Q, K, V Linear(5, 5, no bias), LSTMCell(5n + 6, 512), actor, critic.
    released = 3 * 25 + torch_lstm(5 * n + 6) + HEADS
    _, params = init_params("ssnet", n, shapes_only=True)
    assert count(params) == released - ONE_BIAS


def test_zs_baseline_parameter_count_matches_release_with_the_stated_substitution():
    # BaseModel as released: conv1 Conv2d(512, 64, 1), embed_glove Linear(300, 64), embed_action Linear(6, 10),
    # pointwise Conv2d(138, 64, 1), LSTMCell(3136, 512), actor, critic (action_predict_linear unused).
    released = (512 * 64 + 64) + (300 * 64 + 64) + (6 * 10 + 10) + (138 * 64 + 64) + torch_lstm(3136) + HEADS
    # The substitution: the 512 ResNet channels become a learned class embedding (tokens x 64) plus depth.
    substituted = released - (512 * 64 + 64) + viewgrid.NUM_TOKENS * 64 + (65 * 64 + 64)
    ctx = {"target_glove": np.zeros((22, 300), np.float32)}
    obs = {"token": np.zeros((2, 49), np.int32), "depth": np.zeros((2, 49), np.float32),
           "target": np.zeros(2, np.int32)}
    _, params = init_params("zs_baseline", 93, ctx, obs, shapes_only=True)
    assert count(params) == substituted - ONE_BIAS


@pytest.mark.parametrize("split", ["normal", "14_8"])
def test_mjolnir_parameter_count_matches_release(split):
    n = len(parse_split(split).rows)
    d = n + 300
    # MJOLNIR_O as released (n = 101 there): A (a Parameter, trained), embed_action Linear(6, 10),
    # LSTMCell(10 + 5n + 512, 512), actor, critic, W0, W1 (d x d), W2 (d x 5), W3 (10 x 1), final_mapping
    # Linear(n, 512); all_glove is a Parameter with requires_grad False, action_predict_linear is unused.
    released = n * n + 70 + torch_lstm(10 + 5 * n + 512) + HEADS + 2 * d * d + d * 5 + 10 + (n * 512 + 512)
    ctx = {"adj": np.eye(n, dtype=np.float32), "node_glove": np.zeros((n, 300), np.float32)}
    _, params = init_params("mjolnir", n, ctx, shapes_only=True)
    assert count(params) == released - ONE_BIAS


def test_release_adjacency_normalisation():
    a = np.array([[1, 1, 0], [0, 1, 0], [1, 1, 1]], np.float32)  # directed, as the stored graph
    d = 1 / np.sqrt(a.sum(1))
    want = np.array([[d[i] * a[j, i] * d[j] for j in range(3)] for i in range(3)])  # (A D)^T D, by hand
    np.testing.assert_allclose(mjolnir.normalize_adj(a), want, rtol=1e-6)
    full = mjolnir.adjacency_101()
    assert full.shape == (101, 101) and full.sum() == 614 and np.diag(full).sum() == 54  # as stored: 614 edges
    empty = np.zeros((2, 2), np.float32)
    assert (mjolnir.normalize_adj(empty) == 0).all()  # the release maps 1/sqrt(0) to 0


def test_gcn_against_numpy_version_of_the_release():
    n = 7
    rng = np.random.default_rng(0)
    adj = rng.random((n, n)).astype(np.float32)
    glove = rng.normal(size=(n, 300)).astype(np.float32)
    obs = np.zeros((3, n, 5), np.float32)
    obs[:, :, 0] = rng.random((3, n)) < 0.5
    obs[:, :, 1:4] = rng.random((3, n, 3)) * obs[:, :, :1]
    obs[:, :, 4] = rng.random(n)
    ctx = {"adj": jnp.asarray(adj), "node_glove": jnp.asarray(glove)}
    net, params = init_params("mjolnir", n, ctx, jnp.asarray(obs))
    prepared = net.apply(params, ctx, method="prepare")
    got = net.apply(params, jnp.asarray(obs), prepared, method="gcn")
    p = jax.tree.map(np.asarray, params["params"])
    A = p["graph"]["adj"]
    np.testing.assert_array_equal(A, adj)  # initialised with the given graph
    relu = lambda x: np.maximum(x, 0)  # noqa: E731
    for b in range(3):  # MJOLNIR_O.new_gcn_embed, one observation at a time
        x = np.concatenate([np.repeat(obs[b, None, :, 0], n, 0), glove], 1)
        x = relu(A @ x @ p["graph"]["W0"])
        x = relu(A @ x @ p["W1"])
        x = relu(A @ x @ p["W2"])
        x = relu(A @ np.concatenate([x, obs[b]], 1) @ p["W3"])
        want = x.reshape(1, n) @ p["final_mapping"]["kernel"] + p["final_mapping"]["bias"]
        np.testing.assert_allclose(got[b], want[0], rtol=2e-4, atol=2e-5)
    # and the whole forward: the LSTM input is [5n context, action embedding, 512]
    carry, logits, value = net.apply(params, models.get("mjolnir").initial_carry(3), jnp.asarray(obs),
                                     jnp.zeros((3, 6)), ctx)
    chex.assert_shape([logits, value, carry[0]], [(3, 6), (3,), (3, 512)])
    assert p["lstm"]["kernel"].shape == (5 * n + 10 + 512 + 512, 4 * 512)


def test_first_layer_backward_matches_autodiff():
    """MJOLNIR's hand-written first-layer backward (sums as matrix products) against autodiff of the formula."""
    a1, u, c, w = randn(7, (5,)), randn(8, (3, 4)), randn(9, (5, 4)), randn(10, (5, 3, 4))
    plain = lambda a1, u, c: jax.nn.relu(a1[:, None, None] * u[None] + c[:, None, :])  # noqa: E731
    np.testing.assert_array_equal(mjolnir.first_layer(a1, u, c), plain(a1, u, c))
    loss = lambda f: lambda *x: (f(*x) * w).sum()  # noqa: E731
    got = jax.grad(loss(mjolnir.first_layer), argnums=(0, 1, 2))(a1, u, c)
    want = jax.grad(loss(plain), argnums=(0, 1, 2))(a1, u, c)
    for g, r in zip(got, want):
        np.testing.assert_allclose(g, r, rtol=1e-5, atol=1e-6)


def test_unknown_model_names_the_valid_ones():
    with pytest.raises(UserError, match="unknown model 'ssnt': models are ssnet, zs_baseline, mjolnir, random"):
        models.get("ssnt")


@pytest.fixture(scope="module")
def kitchen(bank):
    b, info = bank
    return b, info, info["scenes"].index("FloorPlan1")


def test_hierarchical_reward_on_scripted_trajectories(kitchen):
    """A Toaster episode in FloorPlan1: parents reward their c2p probability the first time they are seen,
    the largest first when several are, and never twice in an episode; a reset clears the record."""
    b, info, s = kitchen
    split = parse_split("18_4")  # Toaster unseen: it is still a target the reward can be asked about
    p = E.make_params(b, split, tables=mjolnir.tables)
    cfg = Lr.model_env(E.EnvConfig(num_rows=len(split.rows)), models.get("mjolnir"))
    target = TARGET_INDEX["Toaster"]
    parents = mjolnir.c2p_prob()["Kitchen"]["Toaster"]
    det = np.asarray(b.det_class)
    off, num = int(b.pose_offset[s]), int(b.num_poses[s])
    kept = set(split.rows)

    def seen_parents(pose):
        vis = {VOCAB[c] for c in det[pose] if c >= 0 and c in kept}
        return {k: v for k, v in parents.items() if k in vis}

    # a start pose that sees no parent, and a walk of random actions from it
    start = next(q for q in range(off, off + num, 2) if not seen_parents(q))
    slot = int(np.flatnonzero(np.asarray(b.target_id[s]) == target)[0])
    state = E.start_state(p, s, slot, (start - off) // 16, (start - off) // 2 % 8, 30)
    rng = np.random.default_rng(3)
    rewarded, checked = set(), 0
    for _ in range(200):
        a = int(rng.integers(0, 5))  # no Done: the episode goes on
        nxt = int(b.next_pose[int(state.pose), a])
        fresh = {k: v for k, v in seen_parents(nxt).items() if k not in rewarded}
        state, r, term, trunc, _ = E.transition(cfg, p, state.replace(t=jnp.zeros((), jnp.int32)), a)
        if fresh:
            best = max(fresh.values())
            name = next(k for k, v in fresh.items() if v == best)  # the first in the file's order on a tie
            assert float(r) == pytest.approx(best), (fresh, float(r))
            rewarded.add(name)
            checked += 1
        else:
            assert float(r) == pytest.approx(E.STEP_PENALTY)
    assert checked >= 2  # the walk did meet parents (and more than one)
    # partial_reward=false: only the step penalty
    p_off = p.replace(partial_reward=jnp.asarray(False))
    fresh_state = E.start_state(p, s, slot, (start - off) // 16, (start - off) // 2 % 8, 30)
    for a in range(5):
        _, r, *_ = E.transition(cfg, p_off, fresh_state, a)
        assert float(r) == pytest.approx(E.STEP_PENALTY)
    assert int(E.start_state(p, s, slot, 0, 0, 30).rewarded) == 0


def test_view_grid_agrees_with_the_visibility_test(bank):
    """Where a cell's ray meets a vocabulary object well within 1.5 m, the detector sees that class; what
    the detector sees with a large box shows in the grid; pose order is the bank's."""
    from zson_jax.ithor import read_package

    b, info = bank
    raw = read_package()
    agree = total = big_seen = big_total = 0
    for name in ("FloorPlan1", "FloorPlan215", "FloorPlan305", "FloorPlan412"):
        s = info["scenes"].index(name)
        tokens, depth = viewgrid.scene_grids(raw[name])
        off, num = int(b.pose_offset[s]), int(b.num_poses[s])
        assert len(tokens) == num
        det = np.asarray(b.det_class[off:off + num])
        feat = np.asarray(b.det_feat[off:off + num])
        for q in range(0, num, 7):
            near = (tokens[q] >= viewgrid.FIRST_CLASS) & (depth[q] < 1.2)
            cls = set((tokens[q][near] - viewgrid.FIRST_CLASS).tolist())
            dets = set(det[q][det[q] >= 0].tolist())
            agree += len(cls & dets)
            total += len(cls)
            grid_all = set((tokens[q][tokens[q] >= viewgrid.FIRST_CLASS] - viewgrid.FIRST_CLASS).tolist())
            for k in np.flatnonzero((det[q] >= 0) & (feat[q, :, 2] > 0.25)):  # boxes over a quarter frame
                big_total += 1
                big_seen += int(det[q, k]) in grid_all
    assert total > 200 and big_total > 100
    assert agree / total > 0.9, agree / total
    assert big_seen / big_total > 0.8, big_seen / big_total


def test_view_grid_on_a_hand_made_scene():
    from conftest import make_scene, obj

    # a fridge 1 m ahead of the camera at (0, 0) facing +z; a closed cabinet holding a mug to the right
    objs = [obj("Fridge|1", "Fridge", [-0.4, 0.0, 1.0], [0.4, 2.2, 1.6]),
            obj("Cabinet|1", "Cabinet", [2.0, 0.0, -0.5], [3.0, 2.5, 0.5], openable=True),
            obj("Mug|1", "Mug", [2.4, 1.2, -0.1], [2.6, 1.4, 0.1], parents=["Cabinet|1"])]
    scene = make_scene(objs, [[0.0, 0.0]])
    tokens, depth = viewgrid.scene_grids(scene, positions=np.array([[0.0, 0.0]]))
    centre = 24  # row 3, column 3 of the 7 x 7 grid, looking ahead (rotation 0, horizon 0)
    assert tokens[0, centre] == viewgrid.FIRST_CLASS + VOCAB_INDEX["Fridge"]
    assert depth[0, centre] == pytest.approx(1.0, abs=1e-3)
    right = 2 * 2  # rotation 90 (faces +x), horizon 0: the closed cabinet, not the mug inside
    assert tokens[right, centre] == viewgrid.FIRST_CLASS + VOCAB_INDEX["Cabinet"]
    assert tokens[1, 48] == viewgrid.FLOOR  # bottom-right cell looking down at an empty floor


@pytest.fixture(scope="module")
def eight_scenes(tmp_path_factory):
    """A scene file of eight real iTHOR floorplans, a training and a test one per room type: ZS-Baseline's view
    grids of these build in seconds, those of all 120 scenes in half a minute."""
    import dataclasses

    from zson_jax.ithor import IMPORT_FORMAT, read_package, write_package
    from zson_jax.scenes import load_bank

    raw = read_package()
    names = [f"FloorPlan{base + i}" for base in (0, 200, 300, 400) for i in (1, 21)]
    path = tmp_path_factory.mktemp("eight") / "eight.json.gz"
    write_package([dataclasses.replace(raw[n], room_type=raw[n].room, split="train" if raw[n].is_train else "test")
                   for n in names], path, {"test": "eight iTHOR scenes"}, fmt=IMPORT_FORMAT)
    return path, load_bank(path)


@pytest.mark.parametrize("name", ["ssnet", "zs_baseline", "mjolnir"])
def test_short_training_run_per_model(bank, eight_scenes, name):
    """Two updates through make_train: finite losses, parameters that move, the model's observation shape
    (ZS-Baseline on eight scenes: its view grids of the 120 would take this test half a minute). The static
    config is the command line's of test_cli.TINY (bfloat16, 2 updates per call), so that the compiled programs
    are the ones its runs of the same model compile (the suite's compilation cache shares them)."""
    split = parse_split("18_4")
    spec = models.get(name)
    if name == "zs_baseline":
        package, (b, _) = eight_scenes
        ep = E.make_params(b, split, tables=spec.tables, package=str(package))
    else:
        b, _ = bank
        ep = E.make_params(b, split, tables=spec.tables)
    static = Lr.StaticConfig(env=E.EnvConfig(num_rows=len(split.rows)), model=name, num_envs=4, rollout_steps=5,
                             updates_per_call=2, matmul_dtype="bfloat16")
    init, update, chunk, train, _ = Lr.make_train(static)
    r0 = jax.jit(init)(jax.random.PRNGKey(0), Lr.HParams.make(lr=1e-3), ep)
    r, m = jax.jit(chunk)(r0, Lr.HParams.make(lr=1e-3), ep)
    assert int(r.updates) == 2 and float(m["steps"]) == 40
    assert all(np.isfinite(float(v)) for v in m.values())
    moved = jax.tree.map(lambda a, c: bool(jnp.any(a != c)), r0.params, r.params)
    assert all(jax.tree.leaves(moved)), moved
    if name == "zs_baseline":
        chex.assert_shape([r.obs["token"], r.obs["depth"]], [(4, 49), (4, 49)])
    else:
        chex.assert_shape(r.obs, (4, len(split.rows), 5))


def test_random_model_cannot_be_trained():
    static = Lr.StaticConfig(env=E.EnvConfig(num_rows=97), model="random")
    with pytest.raises(ValueError, match="no parameters to train"):
        Lr.make_train(static)


@pytest.mark.parametrize("split_name", ["14_8", "Television"])
def test_hierarchical_reward_pays_only_for_parents_the_split_keeps(bank, split_name):
    """The zero-shot protocol for MJOLNIR-o's reward: a parent class that the split removes from the input (one of
    its unseen classes) is never paid for, so the reward cannot reveal what the input hides. Each target's
    parent table is the c2p file's parents in its order with the removed ones left out. Both splits remove a parent
    (14_8's Television and Mirror, parents of Painting, Laptop, Pillow and others; 18_4 removes none), so the check
    bites: a reward that kept every parent fails it."""
    split = parse_split(split_name)
    b = bank[0]
    bits, prob = mjolnir.parent_tables(b, split)
    kept, c2p = set(split.rows), mjolnir.c2p_prob()
    from zson_jax.vocab import ROOM_OF_TARGET, TARGETS

    dropped = 0
    for t, name in enumerate(TARGETS):
        listed = [(p, v) for p, v in c2p[mjolnir.C2P_ROOM[ROOM_OF_TARGET[name]]].get(name, {}).items()
                  if p in VOCAB_INDEX]
        want = [v for p, v in listed if VOCAB_INDEX[p] in kept]
        dropped += len(listed) - len(want)
        np.testing.assert_array_equal(prob[t, :len(want)], np.float32(want))
        assert not prob[t, len(want):].any() and bits[:, t].max() < (1 << len(want))
    assert dropped > 0


def test_mjolnir_starts_from_the_normalised_adjacency_of_the_kept_classes(bank):
    """The GCN's A starts as the release's D^-1/2 A0^T D^-1/2 of the split's kept rows, not the raw 0/1 graph (the
    GCN test above checks the formula on the table it is handed; this checks the table a run is handed)."""
    from zson_jax.config import TrainConfig, parse_overrides
    from zson_jax.run import Experiment

    ex = Experiment(parse_overrides(TrainConfig, ["model=mjolnir", "split=14_8", "num_envs=2", "matmul_dtype=float32"]))
    rows = list(parse_split("14_8").rows)
    raw = mjolnir.adjacency_101()[np.ix_(rows, rows)]
    want = mjolnir.normalize_adj(raw)
    assert not np.array_equal(want, raw) and ((want > 0) & (want < 1)).any()
    np.testing.assert_array_equal(np.asarray(ex.env_params.extra["adj"]), want)
    runner = jax.jit(ex.init)(jax.random.PRNGKey(0), ex.hp, ex.env_params)
    np.testing.assert_array_equal(np.asarray(runner.params["params"]["graph"]["adj"]), want)
