"""The evaluation protocol on the real bank: the episode list against the scene lists and the split, and the
evaluator's loop under scripted policies and uniform actions against numpy references."""

import flax.linen as nn
import jax.numpy as jnp
import numpy as np
import pytest

from zson_jax import env as E
from zson_jax import evaluation as EV
from zson_jax import models
from zson_jax.actions import DONE, NUM_ACTIONS
from zson_jax.models.base import ModelOptions, ModelSpec, Policy
from zson_jax.models.uniform import no_observation
from zson_jax.scenes import NUM_HOR, NUM_ROT, UNREACHABLE
from zson_jax.vocab import ROOM_TYPES, TARGETS, TARGETS_BY_ROOM, TEST_SCENES, VAL_SCENES, parse_split

LEFT = 1


@pytest.mark.parametrize("split_name,scenes", [("14_8", "test"), ("18_4", "test"), ("14_8", "val")])
def test_episode_list_follows_the_protocol(bank, split_name, scenes):
    b, info = bank
    split = parse_split(split_name)
    pool = EV.scene_pool(b, scenes)
    want = TEST_SCENES if scenes == "test" else VAL_SCENES  # the generic rule gives the named iTHOR sets
    assert set(np.array(info["scenes"])[pool]) == set(want)
    ep = EV.make_episodes(b, split, episodes_per_room=30, seed=0, pool=pool)
    names = np.array(info["scenes"])[ep["scene"]]
    assert np.isin(names, TEST_SCENES if scenes == "test" else VAL_SCENES).all()
    room_of_scene = np.asarray(b.room)[ep["scene"]]
    np.testing.assert_array_equal(room_of_scene, ep["room"])
    target = np.asarray(b.target_id)[ep["scene"], ep["slot"]]
    for g, group in enumerate(EV.GROUPS):
        for r, room in enumerate(ROOM_TYPES):
            sel = (ep["group"] == g) & (ep["room"] == r)
            classes = split.unseen if group == "unseen" else split.seen
            want = [t for t in TARGETS_BY_ROOM[room] if t in classes]
            assert sel.sum() == (30 if want else 0)
            assert {TARGETS[t] for t in target[sel]} <= set(want)
    assert np.asarray(b.target_ok)[ep["scene"], ep["slot"]].all()
    assert (ep["pos"] >= 0).all() and (ep["pos"] < np.asarray(b.num_positions)[ep["scene"]]).all()
    assert ((ep["rot"] >= 0) & (ep["rot"] < NUM_ROT)).all()
    # starts drawn uniformly: positions spread over each scene's range, every rotation about equally often
    assert abs(((ep["pos"] + 0.5) / np.asarray(b.num_positions)[ep["scene"]]).mean() - 0.5) < 0.05
    assert np.bincount(ep["rot"], minlength=NUM_ROT).min() > 0.5 * len(ep["rot"]) / NUM_ROT
    np.testing.assert_array_equal(ep["max_steps"], np.where(ep["room"] == ROOM_TYPES.index("LivingRoom"), 200, 100))
    pose = np.asarray(b.pose_offset)[ep["scene"]] + (ep["pos"] * NUM_ROT + ep["rot"]) * NUM_HOR  # horizon 0
    np.testing.assert_array_equal(ep["L"], np.asarray(b.L)[pose, ep["slot"]])
    assert (ep["L"] >= 1).all() and (ep["L"] < UNREACHABLE).all()
    # a fixed seed fixes the list; another seed gives another
    again = EV.make_episodes(b, split, episodes_per_room=30, seed=0, pool=pool)
    other = EV.make_episodes(b, split, episodes_per_room=30, seed=1, pool=pool)
    assert all((ep[k] == again[k]).all() for k in ep) and (ep["scene"] != other["scene"]).any()


class Scripted(Policy):
    """Turns left at every step and calls Done at the steps in `done_at` (counted from 1 in its carry)."""

    done_at: tuple = ()

    @nn.compact
    def __call__(self, carry, obs, prev_probs, ctx=None, prepared=None, train=False):
        t = carry + 1
        done = jnp.isin(t, jnp.asarray(self.done_at or (-1,)))
        action = jnp.where(done, DONE, LEFT)
        return t, jnp.where(jnp.arange(NUM_ACTIONS) == action[:, None], 0.0, -1e9), jnp.zeros(t.shape)


def scripted_spec(name, done_at):
    return ModelSpec(name, name, lambda opts: Scripted(done_at=done_at), lambda opts: 0, observation=no_observation,
                     initial_carry=lambda n: jnp.zeros(n, jnp.int32), trainable=False)


@pytest.fixture(scope="module")
def world(bank):
    b, info = bank
    split = parse_split("18_4")
    ep = EV.make_episodes(b, split, episodes_per_room=100, seed=0)
    return b, split, E.make_params(b, split), E.EnvConfig(num_rows=len(split.rows)), ep


def run_policy(world, name):
    b, split, p, cfg, ep = world
    return EV.evaluate({}, name, ModelOptions(num_rows=cfg.num_rows), cfg, p, ep, seed=0)


def test_evaluator_loop_stops_ended_episodes_and_caps_steps(world, monkeypatch):
    b, split, p, cfg, ep = world
    monkeypatch.setitem(models.MODELS, "done_at_3", scripted_spec("done_at_3", (3, 50)))
    monkeypatch.setitem(models.MODELS, "never_done", scripted_spec("never_done", ()))
    # Done at step 3: every episode ends there (a later Done must not count), success where the target is
    # visible after two left turns.
    success, length = run_policy(world, "done_at_3")
    nxt = np.asarray(b.next_pose)
    start = np.asarray(b.pose_offset)[ep["scene"]] + (ep["pos"] * NUM_ROT + ep["rot"]) * NUM_HOR
    pose = nxt[nxt[start, LEFT], LEFT]
    target = np.asarray(b.target_id)[ep["scene"], ep["slot"]]
    visible = (np.asarray(b.success)[pose] >> target) & 1 == 1
    np.testing.assert_array_equal(length, 3)
    np.testing.assert_array_equal(success, visible)
    assert 0 < visible.sum() < len(visible)
    # the loop stops once every episode has ended: the trace holds the three steps and nothing after them
    # (a loop run on to the 200-step cap would record the policy's left turns there)
    s2, n2, tr = EV.evaluate({}, "done_at_3", ModelOptions(num_rows=cfg.num_rows), cfg, p, ep, seed=0, trace=True)
    np.testing.assert_array_equal(s2, success)
    np.testing.assert_array_equal(n2, length)
    np.testing.assert_array_equal(tr["action"][:3], np.array([LEFT, LEFT, DONE])[:, None].repeat(len(ep["L"]), 1))
    np.testing.assert_array_equal(tr["pose"][1:3], np.stack([nxt[start, LEFT], pose]))
    assert tr["action"].shape == (200, len(ep["L"])) and not tr["action"][3:].any() and not tr["pose"][3:].any()
    # Done at step 150 only: episodes capped at 100 stay ended (a Done at their frozen pose must not count);
    # living-room episodes end at 150, successful where the target is visible after 149 left turns.
    monkeypatch.setitem(models.MODELS, "done_at_150", scripted_spec("done_at_150", (150,)))
    success, length = run_policy(world, "done_at_150")
    pose = start
    for _ in range(149):
        pose = nxt[pose, LEFT]
    living = ep["max_steps"] == 200
    visible = (np.asarray(b.success)[pose] >> target) & 1 == 1
    np.testing.assert_array_equal(length, np.where(living, 150, 100))
    np.testing.assert_array_equal(success, living & visible)
    assert (visible & ~living).any() and (visible & living).any()
    # never Done: every episode runs to its room's cap (200 in living rooms) and fails
    success, length = run_policy(world, "never_done")
    np.testing.assert_array_equal(length, ep["max_steps"])
    assert not success.any()


def test_random_policy_matches_a_numpy_random_walk(world):
    """Uniform actions: the evaluator's success rate and mean length against a numpy simulation of the same
    episodes (another random stream, many repeats), within 4 standard errors."""
    b, split, p, cfg, ep = world
    success, length = run_policy(world, "random")
    nxt, bits = np.asarray(b.next_pose), np.asarray(b.success)
    target = np.asarray(b.target_id)[ep["scene"], ep["slot"]]
    rng = np.random.default_rng(0)
    reps = 20
    pose = np.tile(np.asarray(b.pose_offset)[ep["scene"]] + (ep["pos"] * NUM_ROT + ep["rot"]) * NUM_HOR, reps)
    tgt, cap = np.tile(target, reps), np.tile(ep["max_steps"], reps)
    active, ok, n = np.ones(len(pose), bool), np.zeros(len(pose), bool), np.zeros(len(pose), int)
    for t in range(int(cap.max())):
        a = rng.integers(0, NUM_ACTIONS, len(pose))
        stop = active & (a == DONE)
        ok |= stop & ((bits[pose] >> tgt) & 1 == 1)
        n += active
        pose = np.where(active, nxt[pose, a], pose)
        active &= ~stop & (n < cap)
    sr, ref = success.mean(), ok.mean()
    se = np.sqrt(ref * (1 - ref) / len(success)) * np.sqrt(1 + 1 / reps)
    assert abs(sr - ref) < 4 * se, (sr, ref, se)
    mean_len, ref_len = length.mean(), n.mean()
    assert abs(mean_len - ref_len) < 4 * n.std() / np.sqrt(len(length)), (mean_len, ref_len)
    assert (length <= ep["max_steps"]).all() and (length[success] >= ep["L"][success]).all()
