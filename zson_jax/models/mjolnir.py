"""MJOLNIR-o as the SSNet release runs it (its models/mjolnir_o.py), and MJOLNIR's hierarchical reward.

A GCN over the n kept vocabulary classes (the split's unseen classes removed from the nodes and the graph)
with the release's normalised adjacency A = D^-1/2 A0^T D^-1/2 (D the row sums of the 0/1 graph A0;
A0 = data/mjolnir_adjacency_101.tsv; A is a trained parameter, as released). Node input: [the one-hot of the
visible classes, the same for every node; the node's 300-d word vector] (n + 300); three layers A X W with
ReLU (n + 300 -> n + 300 -> n + 300 -> 5), concatenated with the node's context row [v, xc, yc, area, CS] (10),
a fourth layer A X W3 to 1 with ReLU, then Linear(n -> 512). LSTM input: the flattened context rows (5n), the
previous action's probabilities through Linear(6 -> 10) and ReLU, the 512. LSTMCell 512, actor-critic.

The first layer's product splits as A X W0 = (A 1) (onehot W0[:n]) + A G W0[n:]: the second term depends on
the parameters only, so `prepare` computes it once per update and a step costs one (n x (n+300)) product
for it instead of n of them.
"""

from __future__ import annotations

import json
from importlib import resources

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from zson_jax.actions import NUM_ACTIONS
from zson_jax.embeddings import class_matrix
from zson_jax.models.base import ModelOptions, Policy
from zson_jax.models.layers import (HIDDEN, LSTMCell, lstm_flops, matmul, norm_col_init, packed_lstm, torch_uniform,
                                    xavier_uniform)
from zson_jax.vocab import ROOM_OF_TARGET, TARGETS, VOCAB, VOCAB_INDEX

GLOVE_DIM = 300
EMBED = 512  # final_mapping's width
MAX_PARENTS = 32  # bits of EnvState.rewarded
C2P_ROOM = {"Kitchen": "Kitchen", "LivingRoom": "Living_Room", "Bedroom": "Bedroom", "Bathroom": "Bathroom"}


def adjacency_101() -> np.ndarray:
    """MJOLNIR's 0/1 object graph over the 101 vocabulary classes, as stored (directed, self-loops)."""
    a = np.zeros((len(VOCAB), len(VOCAB)), np.float32)
    text = resources.files("zson_jax.data").joinpath("mjolnir_adjacency_101.tsv").read_text()
    for line in text.splitlines():
        if line.strip() and not line.startswith("#"):
            r, c = line.split("\t")
            a[VOCAB_INDEX[r], VOCAB_INDEX[c]] = 1.0
    return a


def normalize_adj(a: np.ndarray) -> np.ndarray:
    """The release's normalize_adj: (A0 D^-1/2)^T D^-1/2 with D the row sums of A0 (0 where a row is empty)."""
    rowsum = a.sum(1)
    d = np.where(rowsum > 0, 1.0 / np.sqrt(np.where(rowsum > 0, rowsum, 1.0)), 0.0)
    return ((a * d[None, :]).T * d[None, :]).astype(np.float32)


def c2p_prob() -> dict:
    return json.loads(resources.files("zson_jax.data").joinpath("mjolnir_c2p_prob.json").read_text())


def parent_tables(bank, split) -> tuple[np.ndarray, np.ndarray]:
    """(parent_bits (N, 22) uint32, parent_prob (22, MAX_PARENTS) float32): bit j of parent_bits[p, t] is set
    when the j-th parent class of target t (mjolnir_c2p_prob.json, by t's room type, in the file's order;
    only classes kept as rows of the split) is visible from pose p."""
    probs = c2p_prob()
    kept = set(split.rows)
    det = np.asarray(bank.det_class)
    visible = np.zeros((det.shape[0], len(VOCAB) + 1), bool)
    visible[np.arange(det.shape[0])[:, None], np.where(det >= 0, det, len(VOCAB))] = True
    bits = np.zeros((det.shape[0], len(TARGETS)), np.uint32)
    prob = np.zeros((len(TARGETS), MAX_PARENTS), np.float32)
    for t, name in enumerate(TARGETS):
        parents = [(VOCAB_INDEX[p], v) for p, v in probs[C2P_ROOM[ROOM_OF_TARGET[name]]].get(name, {}).items()
                   if p in VOCAB_INDEX and VOCAB_INDEX[p] in kept]
        if len(parents) > MAX_PARENTS:
            raise ValueError(f"{name} has {len(parents)} parent classes, more than {MAX_PARENTS}")
        for j, (c, v) in enumerate(parents):
            bits[:, t] |= visible[:, c].astype(np.uint32) << np.uint32(j)
            prob[t, j] = v
    return bits, prob


def tables(bank, split, glove_path=None, package=None) -> dict:
    bits, prob = parent_tables(bank, split)
    rows = list(split.rows)
    return {"adj": normalize_adj(adjacency_101()[np.ix_(rows, rows)]),
            "node_glove": class_matrix([VOCAB[r] for r in rows], glove_path).astype(np.float32),
            "parent_bits": bits, "parent_prob": prob}


def hierarchical_reward(params, state, nxt):
    """MJOLNIR's partial reward (the release's get_partial_reward), per class: at a step where a parent class
    of the target not yet rewarded in this episode is visible, the reward is its child-to-parent probability
    (the largest if several, the first in the file's order on a tie) times partial_reward_scale, and that
    parent counts as rewarded; else the step penalty."""
    ex = params.extra
    fresh = ex["parent_bits"][nxt, state.target] & ~state.rewarded
    on = ((fresh >> jnp.arange(MAX_PARENTS, dtype=jnp.uint32)) & 1) == 1
    p = jnp.where(on, ex["parent_prob"][state.target], -1.0)
    best = jnp.argmax(p)
    gain = fresh != 0
    return gain, params.partial_reward_scale * p[best], state.replace(
        rewarded=state.rewarded | (jnp.uint32(1) << best.astype(jnp.uint32)))


@jax.custom_vjp
def first_layer(a1, u, c):
    """ReLU((A 1)_i u_b + C_i) over nodes i and environments b: (n,), (B, d), (n, d) -> (n, B, d). The backward
    sums over environments and nodes as matrix products; XLA:CPU's reductions of autodiff's broadcasts took
    three times as long."""
    return nn.relu(a1[:, None, None] * u[None] + c[:, None, :])


def _first_layer_fwd(a1, u, c):
    y = first_layer(a1, u, c)
    return y, (a1, u, y)


def _first_layer_bwd(res, g):
    a1, u, y = res
    dz = jnp.where(y > 0, g, 0.0)
    flat = dz.reshape(dz.shape[0], -1)
    return flat @ u.reshape(-1), (a1 @ flat).reshape(u.shape), jnp.einsum("nbd,b->nd", dz, jnp.ones(dz.shape[1]))


first_layer.defvjp(_first_layer_fwd, _first_layer_bwd)


class GraphInput(nn.Module):
    """The parameters of A and W0, and what they give before any observation (`MJOLNIR.prepare`)."""

    @nn.compact
    def __call__(self, ctx):
        adj0 = ctx["adj"]
        n = adj0.shape[0]
        d = n + GLOVE_DIM
        adj = self.param("adj", lambda key: adj0)  # initialised with the normalised graph, then trained
        w0 = self.param("W0", torch_uniform(d), (d, d))  # PyTorch's Linear init (the release inits W0-W3 so)
        return {"adj": adj, "a1": adj.sum(1), "c": adj @ (ctx["node_glove"] @ w0[n:]), "w0_onehot": w0[:n]}


class MJOLNIR(Policy):
    num_rows: int
    hidden: int = HIDDEN
    matmul_dtype: str = "float32"
    lstm_product: str = "xla"  # layers.LSTM_PRODUCTS

    def setup(self):
        n = self.num_rows
        d = n + GLOVE_DIM
        self.graph = GraphInput()
        self.W1 = self.param("W1", torch_uniform(d), (d, d))
        self.W2 = self.param("W2", torch_uniform(d), (d, 5))
        self.W3 = self.param("W3", torch_uniform(10), (10, 1))
        self.final_mapping = nn.Dense(EMBED, kernel_init=torch_uniform(n), bias_init=torch_uniform(n))
        self.embed_action = nn.Dense(10, kernel_init=xavier_uniform(), bias_init=nn.initializers.zeros)
        self.lstm = LSTMCell(self.hidden, self.matmul_dtype)
        self.actor = nn.Dense(NUM_ACTIONS, kernel_init=norm_col_init(0.01), bias_init=nn.initializers.zeros)
        self.critic = nn.Dense(1, kernel_init=norm_col_init(1.0), bias_init=nn.initializers.zeros)

    def prepare(self, ctx):
        return {**self.graph(ctx), **packed_lstm(self, self.lstm_product)}

    def gcn(self, obs, prepared):
        """The GCN embedding (B, 512) of observations (B, n, 5). Node-major (n, B, features) inside, so that
        every product, A X and X W alike, is one 2-D matrix product with no transpose of the large arrays."""
        dt = self.matmul_dtype
        adj = prepared["adj"]
        n = obs.shape[1]
        prop = lambda x: matmul(adj, x.reshape(n, -1), dt).reshape(x.shape)  # noqa: E731  A X over nodes
        rows = obs.transpose(1, 0, 2)  # (n, B, 5)
        u = obs[..., 0] @ prepared["w0_onehot"]  # (B, d): the one-hot part, the same for every node
        x = first_layer(prepared["a1"], u, prepared["c"])  # (n, B, d)
        x = nn.relu(matmul(prop(x), self.W1, dt))
        # (A X) W = A (X W): the narrow layers take the product with W first, n + 300 times fewer A X products
        x = nn.relu(prop(matmul(x, self.W2, dt)))
        x = jnp.concatenate([x, rows], -1)  # (n, B, 10)
        x = nn.relu(prop(x @ self.W3))[..., 0]  # (n, B)
        return self.final_mapping(x.T)

    def __call__(self, carry, obs, prev_probs, ctx=None, prepared=None, train=False):
        if prepared is None:
            prepared = self.prepare(ctx)
        B = obs.shape[0]
        a = nn.relu(self.embed_action(prev_probs))
        x = jnp.concatenate([obs.reshape(B, -1), a, self.gcn(obs, prepared)], -1)
        carry, h = self.lstm(carry, x, prepared.get("lstm"))
        return carry, self.actor(h), self.critic(h)[:, 0]


def build(opts: ModelOptions) -> MJOLNIR:
    return MJOLNIR(num_rows=opts.num_rows, matmul_dtype=opts.matmul_dtype, lstm_product=opts.lstm_product)


def forward_flops(opts: ModelOptions) -> int:
    """Multiply-adds x 2 of one forward step for one environment (`prepare` is once per update, not counted)."""
    n = opts.num_rows
    d = n + GLOVE_DIM
    layer1 = n * d  # onehot @ W0[:n]
    layer2 = n * n * d + n * d * d
    layer3 = n * d * 5 + n * n * 5
    layer4 = n * 10 + n * n
    return 2 * (layer1 + layer2 + layer3 + layer4 + n * EMBED + 6 * 10) + lstm_flops(5 * n + 10 + EMBED)
