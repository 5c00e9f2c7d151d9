"""Building blocks the models share: the mixed-precision product, the self-attention, the LSTM cell, the
released code's initialisers and actor-critic heads."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from zson_jax.actions import NUM_ACTIONS

HIDDEN = 512
MATMUL_DTYPES = ("float32", "bfloat16")


@jax.custom_vjp
def bf16_matmul(x, w):
    """x @ w with bfloat16 operands and float32 accumulation and result, backward likewise (the cotangent is
    rounded to bfloat16 for the two gradient products). XLA:CPU runs this form on the AMX units through
    YNNPACK, 3.5x (the LSTM's 256 x 983 x 2048) to 5.6x (2048^3) its float32 product here; a bfloat16
    *result* (plain bf16 @ bf16) is no faster than float32.
    Autodiff of the mixed form would run the backward products in float32, hence the hand-written rule."""
    return _bf16_dot(x, w)


def _bf16_dot(a, b, contract=((1,), (0,))):
    return jax.lax.dot_general(a.astype(jnp.bfloat16), b.astype(jnp.bfloat16), (contract, ((), ())),
                               preferred_element_type=jnp.float32)


def _bf16_matmul_fwd(x, w):
    xb, wb = x.astype(jnp.bfloat16), w.astype(jnp.bfloat16)
    # x^T is kept in (k, m) layout for the weight gradient: XLA:CPU takes a bfloat16 product with a transposed
    # left operand back to float32 (measured), and the barrier keeps the transpose from being folded away.
    return _bf16_dot(xb, wb), (jax.lax.optimization_barrier(xb.T), wb)


def _bf16_matmul_bwd(res, g):
    xt, wb = res
    gb = g.astype(jnp.bfloat16)
    return _bf16_dot(gb, wb, ((1,), (1,))), _bf16_dot(xt, gb)


bf16_matmul.defvjp(_bf16_matmul_fwd, _bf16_matmul_bwd)

LSTM_PRODUCTS = ("xla", "kernel")  # the LSTM's bfloat16 product: XLA's, or the CPU kernel over a packed kernel


@jax.custom_vjp
def packed_matmul(x, w, packed):
    """bf16_matmul(x, w) with the forward through the CPU kernel (csrc/product.cc) over `packed`, w as
    kernels.pack_bf16 packs it once per update (the model's prepare): a few rows' product then streams the
    bfloat16 panels once, where XLA:CPU re-lays w out at every call. The backward is bf16_matmul's, over the
    bfloat16 copy of w that the pack made. Equal to bf16_matmul to float32 rounding (the sums run in pairs of k)."""
    from zson_jax import kernels

    return kernels.packed_product(x, packed[0])


def _packed_matmul_fwd(x, w, packed):
    from zson_jax import kernels

    xb = x.astype(jnp.bfloat16)
    return kernels.packed_product(x, packed[0]), (jax.lax.optimization_barrier(xb.T), packed[1])  # bf16_matmul's


def _packed_matmul_bwd(res, g):
    return (*_bf16_matmul_bwd(res, g), None)


packed_matmul.defvjp(_packed_matmul_fwd, _packed_matmul_bwd)


def packed_lstm(module: nn.Module, lstm_product: str, name: str = "lstm"):
    """What a model's prepare gives its LSTMCell `name` for the packed product: {"lstm": packed kernel}, or {}
    where the product is XLA's (and while the parameters are being created)."""
    if lstm_product != "kernel" or module.is_initializing():
        return {}
    from zson_jax import kernels

    return {name: kernels.pack_bf16(jax.lax.stop_gradient(module.variables["params"][name]["kernel"]))}


def as_bits(x):
    """A bfloat16 array as its uint16 bits: XLA:CPU moves (stacks, slices, transposes) bfloat16 arrays through
    float32, converting the whole array at every step of a scan; the bits move as they are."""
    return jax.lax.bitcast_convert_type(x, jnp.uint16)


def from_bits(x):
    return jax.lax.bitcast_convert_type(x, jnp.bfloat16)


def pack_bf16(x):
    """A float32 array (..., 2k) rounded to bfloat16 and carried as float32 (..., k), two bfloat16 per float32
    word: a buffer that only stores and moves it, at half the bytes (unpack_bf16 restores the bfloat16)."""
    b = as_bits(x.astype(jnp.bfloat16))
    return jax.lax.bitcast_convert_type(b.reshape(b.shape[:-1] + (-1, 2)), jnp.float32)


def unpack_bf16(x):
    b = jax.lax.bitcast_convert_type(x, jnp.uint16)
    return from_bits(b.reshape(b.shape[:-2] + (-1,)))


@jax.custom_vjp
def bf16_tap(z, tap):
    """z, with a zero tap (..., k) whose gradient is z's cotangent (..., 2k) as bfloat16 packed by pack_bf16:
    the bfloat16 LSTM's hoisted weight gradient rounds that cotangent to bfloat16 anyway, and the backward scan
    then stacks half the bytes (a bfloat16 stack itself goes through float32 on XLA:CPU, see as_bits)."""
    return z


def _bf16_tap_fwd(z, tap):
    return z, None


def _bf16_tap_bwd(_, g):
    return g, pack_bf16(g)


bf16_tap.defvjp(_bf16_tap_fwd, _bf16_tap_bwd)


def torch_uniform(fan_in):
    """PyTorch's default LSTMCell init, U(-1/sqrt(hidden), 1/sqrt(hidden)), as in the released model."""
    def init(key, shape, dtype=jnp.float32):
        b = 1.0 / jnp.sqrt(fan_in)
        return jax.random.uniform(key, shape, dtype, -b, b)
    return init


def norm_col_init(std):
    """SAVN's norm_col_init: Gaussian columns scaled to norm `std` (0.01 for the actor, 1.0 for the critic)."""
    def init(key, shape, dtype=jnp.float32):
        w = jax.random.normal(key, shape, dtype)
        return w * std / jnp.sqrt(jnp.sum(w ** 2, axis=0, keepdims=True))
    return init


def xavier_uniform(gain=1.0):
    """SAVN's weights_init for Linear and Conv layers: U(-b, b), b = gain * sqrt(6 / (fan_in + fan_out))."""
    return nn.initializers.variance_scaling(gain ** 2, "fan_avg", "uniform")


def rows_independent(fn):
    """`fn` over arrays whose leading axis indexes independent rows (environments). Under vmap (a sweep's
    members) the new axis is merged into that one, so that fn runs unchanged on (members x B, ...) arrays:
    the batched products of the attention with two batch axes ran 1.4x slower on XLA:CPU than with one, and
    the merged form computes each row as the unbatched one does (a member's bits do not depend on the others)."""
    f = jax.custom_batching.custom_vmap(fn)

    @f.def_vmap
    def rule(axis_size, in_batched, *args):
        args = [a if b else jnp.broadcast_to(a, (axis_size,) + a.shape) for a, b in zip(args, in_batched)]
        out = f(*[a.reshape((-1,) + a.shape[2:]) for a in args])
        out = jax.tree.map(lambda o: o.reshape((axis_size, -1) + o.shape[1:]), out)
        return out, jax.tree.map(lambda _: True, out)

    return f


def _attention_weights(q, k):
    return jax.nn.softmax(jnp.einsum("bnd,bmd->bnm", q, k), axis=-1)


@rows_independent
def _attend(q, k, v):
    return jnp.einsum("bnm,bmd->bnd", _attention_weights(q, k), v)


@jax.custom_vjp
def attend(q, k, v):
    """softmax(Q K^T) V over (B, n, d) arrays. The backward recomputes the (B, n, n) weights rather than
    keeping them for every rollout step (that store, its zero fill and its reads were an eighth of a training
    step, and most of its memory), and takes the transposed products through explicit transposes (5% faster
    on XLA:CPU than contracting over the major axis). Attention as a whole is 1.5x faster."""
    return _attend(q, k, v)


def _attend_fwd(q, k, v):
    y = attend(q, k, v)
    return y, (q, k, v, y)


@rows_independent
def _attend_grads(q, k, v, y, dy):
    p = _attention_weights(q, k)
    dp = jnp.einsum("bnd,bmd->bnm", dy, v)
    ds = p * (dp - (dy * y).sum(-1, keepdims=True))  # softmax backward; sum_m p dp = dy . y
    dq = jnp.einsum("bnm,bmd->bnd", ds, k)
    dk = jnp.einsum("bmn,bnd->bmd", ds.transpose(0, 2, 1), q)
    dv = jnp.einsum("bmn,bnd->bmd", p.transpose(0, 2, 1), dy)
    return dq, dk, dv


def _attend_bwd(res, dy):
    return _attend_grads(*res, dy)


attend.defvjp(_attend_fwd, _attend_bwd)


class DenseKernel(nn.Module):
    """The kernel of `nn.Dense(features, use_bias=False)` alone, the same parameter (name, shape, initializer and
    so its initial values), for a path that applies it inside a custom kernel."""
    features: int

    @nn.compact
    def __call__(self, in_features: int):
        return self.param("kernel", nn.initializers.lecun_normal(), (in_features, self.features), jnp.float32)


ATTENTION_IMPLS = ("xla", "kernel")  # the formulation above, or the CPU kernel (csrc/attend.cc)


@jax.custom_vjp
def attend_kernel(x, w):
    """`attend(x w[0], x w[1], x w[2])` through the CPU kernel, the projections included: x (B, n, d), w
    (3, d, d) stacked dense kernels. Each environment's projections and weights are computed and used in L1,
    never stored; the backward recomputes them, the attention weights from each row's log-sum-exp. Equal to the
    XLA formulation to float32 rounding (another order of the sums)."""
    from zson_jax import kernels

    return kernels.attend_forward(x, w)[0]


def _attend_kernel_fwd(x, w):
    from zson_jax import kernels

    y, lse = kernels.attend_forward(x.value, w.value)
    # the residuals' structure tells the backward whether x takes a gradient (a () leaf-less node or None)
    return y, ((x.value, w.value, y, lse), () if x.perturbed else None)


def _attend_kernel_bwd(res, dy):
    from zson_jax import kernels

    args, x_grad = res  # dy is never a symbolic zero here: y is the only output, so JAX calls this only if y is used
    if x_grad is None:  # the input is data (SSNet's observations): the kernel's faster weights-only backward
        return None, kernels.attend_backward_weights(*args, dy)
    return kernels.attend_backward(*args, dy)


attend_kernel.defvjp(_attend_kernel_fwd, _attend_kernel_bwd, symbolic_zeros=True)


class LSTMCell(nn.Module):
    """torch.nn.LSTMCell with one fused kernel over [x, h] (gate order i, f, g, o). Written out rather than
    flax's cell: its orthogonal recurrent init (a QR) hangs XLA:CPU when vmapped for sweeps (jax 0.10.2)."""

    hidden: int
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, carry, x, packed=None):
        """packed: the kernel as packed_lstm packs it (bfloat16 only), for packed_matmul's forward."""
        c, h = carry
        kernel = self.param("kernel", torch_uniform(self.hidden), (x.shape[-1] + self.hidden, 4 * self.hidden))
        bias = self.param("bias", nn.initializers.zeros, (4 * self.hidden,))  # SAVN zero-fills LSTM biases
        xh = jnp.concatenate([x, h], -1)
        # The trainer's hoisted weight gradient (learning.hoisted_weight_grads) keeps the product's input (no-op
        # unless "intermediates" is mutable) and passes a zero tap "z" whose gradient is the gate cotangent; with
        # the tap the kernel takes no gradient here: its gradient is one product over the whole rollout instead of
        # T products and T accumulations in the backward scan.
        self.sow("intermediates", "xh", as_bits(xh.astype(jnp.bfloat16)) if self.matmul_dtype == "bfloat16" else xh)
        if self.has_variable("perturbations", "z"):
            kernel = jax.lax.stop_gradient(kernel)
        if packed is not None and self.matmul_dtype == "bfloat16":
            z = packed_matmul(xh, kernel, packed) + bias
        else:
            z = (bf16_matmul(xh, kernel) if self.matmul_dtype == "bfloat16" else xh @ kernel) + bias
        if self.has_variable("perturbations", "z"):
            tap = self.get_variable("perturbations", "z")
            z = bf16_tap(z, tap) if self.matmul_dtype == "bfloat16" else z + tap
        c, h = lstm_gates(z, c)
        return (c, h), h


def _lstm_gates(z, c):
    i, f, g, o = jnp.split(z, 4, axis=-1)
    si, sf, tg, so = jax.nn.sigmoid(i), jax.nn.sigmoid(f), jnp.tanh(g), jax.nn.sigmoid(o)
    c = sf * c + si * tg
    tc = jnp.tanh(c)
    return (c, so * tc), (si, sf, tg, so, tc)


@jax.custom_vjp
def lstm_gates(z, c):
    """The LSTM's gate nonlinearities: pre-activations z (B, 4H) in the order i, f, g, o and the cell c (B, H) ->
    the new (c, h). The backward is autodiff's, operation for operation (the same bits), keeping six (B, H)
    arrays per step where autodiff's keeps twice as many: each is a per-step write in the rollout's scan."""
    return _lstm_gates(z, c)[0]


def _lstm_gates_fwd(z, c):
    out, acts = _lstm_gates(z, c)
    return out, (*acts, c)


def _lstm_gates_bwd(res, ct):
    si, sf, tg, so, tc, c = res
    dc, dh = ct
    dso, dtc = dh * tc, so * dh
    a = dtc * (1 - tc)
    dc = (dc + a) + a * tc  # autodiff's association: tanh's cotangent is (g + g tanh) (1 - tanh), transposed
    b = (si * dc) * (1 - tg)
    dz = jnp.concatenate([(dc * tg) * (si * (1 - si)), (dc * c) * (sf * (1 - sf)), b + b * tg,
                          dso * (so * (1 - so))], -1)
    return dz, sf * dc


lstm_gates.defvjp(_lstm_gates_fwd, _lstm_gates_bwd)


def matmul(x, w, matmul_dtype: str):
    """x @ w over the last axis of x, in the model's matmul precision (see bf16_matmul)."""
    if matmul_dtype != "bfloat16":
        return x @ w
    return bf16_matmul(x.reshape(-1, x.shape[-1]), w).reshape(x.shape[:-1] + (w.shape[-1],))


def actor_critic(h):
    """The released heads on the LSTM output, created in the calling compact module as `actor` and `critic`:
    Linear(hidden -> 6) and Linear(hidden -> 1) with SAVN's norm_col_init (0.01, 1.0) and zero biases."""
    logits = nn.Dense(NUM_ACTIONS, kernel_init=norm_col_init(0.01), bias_init=nn.initializers.zeros, name="actor")(h)
    value = nn.Dense(1, kernel_init=norm_col_init(1.0), bias_init=nn.initializers.zeros, name="critic")(h)[:, 0]
    return logits, value


def lstm_carry(batch: int, hidden: int = HIDDEN):
    """The zero (c, h) state of an LSTM 512 at an episode start."""
    z = jnp.zeros((batch, hidden), jnp.float32)
    return (z, z)


def lstm_flops(inputs: int, hidden: int = HIDDEN) -> int:
    """Multiply-adds x 2 of one LSTMCell step over `inputs` features plus the actor-critic heads."""
    return (inputs + hidden) * 4 * hidden * 2 + hidden * (NUM_ACTIONS + 1) * 2
