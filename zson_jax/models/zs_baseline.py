"""ZS-Baseline (the paper's Section IV-B, Fig. 3), in the form of the released code's base model (SAVN's):
a 7 x 7 visual feature map -> 1x1 conv to 64, ReLU; the target's 300-d word vector -> Linear 64, ReLU, tiled
over the cells; the previous action's probabilities -> Linear 10, ReLU, tiled; concatenated (138 channels) ->
1x1 conv to 64, ReLU -> flattened 3,136 -> LSTMCell 512 -> actor 6, critic 1; dropout 0.25 in training after
each conv.

The feature map: no renderer is at hand, so ResNet-18's 7 x 7 x 512 map of the frame is replaced by the view
grid of the pose (zson_jax/viewgrid.py: the class and depth of what each cell's ray meets first) through a
learned class embedding (64 channels) and the depth (1 channel); the first 1x1 conv then reads 65 channels
instead of 512. The grids are precomputed per pose (a lookup per step), not ray-cast in the step.
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp
import numpy as np

from zson_jax.embeddings import class_matrix
from zson_jax.models.base import ModelOptions, Policy
from zson_jax.models.layers import HIDDEN, LSTMCell, actor_critic, lstm_flops, matmul, packed_lstm, xavier_uniform
from zson_jax.viewgrid import NUM_TOKENS, check_pose_order, load_grids
from zson_jax.vocab import TARGETS

CELLS = 49  # 7 x 7
EMBED = 64  # the class embedding's width (stands in for the ResNet channels)
WIDTH = 64  # the released convs' output channels
GLOVE_DIM = 300
DROPOUT = 0.25  # the released default dropout_rate
DEPTH_SCALE = 5.0  # metres: depth enters as depth / 5, about 1 at the far wall of an iTHOR room


def tables(bank, split, glove_path=None, package=None) -> dict:
    """Per-pose view grids of the bank and the 22 targets' word vectors."""
    tokens, depth = load_grids(package)
    check_pose_order(tokens, bank.num_poses)
    return {"grid_token": tokens, "grid_depth": depth, "target_glove": class_matrix(TARGETS, glove_path)
            .astype(np.float32)}


def grid_observation(cfg, params, pose, target):
    """What ZS-Baseline sees of one environment: its pose's view grid and the target's index."""
    ex = params.extra
    return {"token": ex["grid_token"][pose].astype(jnp.int32), "depth": ex["grid_depth"][pose].astype(jnp.float32),
            "target": jnp.asarray(target, jnp.int32)}


class ZSBaseline(Policy):
    hidden: int = HIDDEN
    matmul_dtype: str = "float32"
    lstm_product: str = "xla"  # layers.LSTM_PRODUCTS

    def prepare(self, ctx):
        return packed_lstm(self, self.lstm_product)

    @nn.compact
    def __call__(self, carry, obs, prev_probs, ctx=None, prepared=None, train=False):
        drop = nn.Dropout(DROPOUT, deterministic=not train)
        B = prev_probs.shape[0]
        cls = nn.Embed(NUM_TOKENS, EMBED, name="class_embed")(obs["token"])  # (B, 49, 64)
        img = jnp.concatenate([cls, obs["depth"][..., None] / DEPTH_SCALE], -1)  # (B, 49, 65)
        # conv1: a 1x1 convolution is a per-cell Linear; SAVN scales its init by the ReLU gain.
        img = nn.relu(nn.Dense(WIDTH, kernel_init=xavier_uniform(np.sqrt(2.0)), bias_init=nn.initializers.zeros,
                               name="conv1")(img))
        img = drop(img)
        glove = ctx["target_glove"][obs["target"]]  # (B, 300)
        g = nn.relu(nn.Dense(WIDTH, kernel_init=xavier_uniform(), bias_init=nn.initializers.zeros,
                             name="embed_glove")(glove))
        a = nn.relu(nn.Dense(10, kernel_init=xavier_uniform(), bias_init=nn.initializers.zeros,
                             name="embed_action")(prev_probs))
        x = jnp.concatenate([img, jnp.broadcast_to(g[:, None], (B, CELLS, WIDTH)),
                             jnp.broadcast_to(a[:, None], (B, CELLS, 10))], -1)  # (B, 49, 138)
        pw = self.param("pointwise_kernel", xavier_uniform(), (2 * WIDTH + 10, WIDTH))
        pb = self.param("pointwise_bias", nn.initializers.zeros, (WIDTH,))
        x = drop(nn.relu(matmul(x, pw, self.matmul_dtype) + pb))
        # PyTorch flattens (64, 7, 7) channel-major; the order of a flattened input is immaterial to an LSTM.
        carry, h = LSTMCell(self.hidden, self.matmul_dtype, name="lstm")(carry, x.reshape(B, CELLS * WIDTH),
                                                                         (prepared or {}).get("lstm"))
        logits, value = actor_critic(h)
        return carry, logits, value


def build(opts: ModelOptions) -> ZSBaseline:
    return ZSBaseline(matmul_dtype=opts.matmul_dtype, lstm_product=opts.lstm_product)


def forward_flops(opts: ModelOptions) -> int:
    """Multiply-adds x 2 of one forward step for one environment (the embedding lookup is free)."""
    conv1 = CELLS * (EMBED + 1) * WIDTH
    embeds = GLOVE_DIM * WIDTH + 6 * 10
    pointwise = CELLS * (2 * WIDTH + 10) * WIDTH
    return 2 * (conv1 + embeds + pointwise) + lstm_flops(CELLS * WIDTH)

