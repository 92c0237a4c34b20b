"""S copies of the actor and critic as stacked numpy arrays, with hand-written gradients and optimizers.

The seed-batched learner (:mod:`trainables.ppo.batched`) trains S independent learners of one network
shape at once. Every parameter has a leading member axis: a linear layer of member s is
``W[s] (in, out)``, ``b[s] (1, out)``, all views into one flat ``(S, P)`` float32 array per network, so
gradient clipping and Adam are a handful of whole-array operations for all members together. A matmul of
stacked ``(S, m, k) @ (S, k, n)`` arrays makes one BLAS GEMM call per member with that member's shapes
only, so a member's numbers do not depend on how many members share the stack (the learner's tests check
this bit for bit).

Why numpy and not torch (measured on the 2-core development machine, one thread): a stacked float32
GEMM runs at 90-110 GFLOP/s in both numpy (OpenBLAS) and torch (MKL, ``bmm``; numpy was 0-20% faster on
these shapes), but a numpy operation costs about 1 us of overhead against 5-10 us for a torch operation
under autograd. A torch version of this update (``baddbmm`` layers, autograd, per-member gradient
clipping, foreach Adam; a scratch prototype) took, per member and env step, 105 us at S = 5 and 85 us at
S = 10 on Hopper-shaped nets (11-128-128-128-3 / 11-128-128-1, minibatch 256, 80 steps per 2048 env
steps) and 8.1 / 6.8 us on CartPole-shaped ones (4-64-128-64-2, minibatch 96, 15 steps per 1400); this
module's update takes about 55 and 4.5 us at S = 5 (``benchmarks/throughput.py`` prints the phase
split). Hopper's update is arithmetic-bound (3.1 MFLOP per env step; the GEMMs alone are ~60% of it at
~95 GFLOP/s), CartPole's overhead-bound, where numpy's cheaper operations matter most.

Conventions: ``S`` members, ``B`` rows (a minibatch or a whole rollout), ``P`` parameters of a network.
Arithmetic follows the array dtype, so the same code runs in float64 for the gradient tests. Gradients
are those torch autograd gives for the same losses (``tests/test_batched_gradients.py``), including its
rules at the edges: ``clamp`` passes the gradient inside its closed bounds, ``relu`` where its output is
> 0, and ties of the surrogate's two branches as :func:`surrogate_grad` says.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from torch import nn

from trainables.ppo.networks import LOG_STD_MAX, LOG_STD_MIN

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_LOG2 = math.log(2.0)


_SMALL_AXIS = 8


def sum_last(x: np.ndarray) -> np.ndarray:
    """x (..., n) summed over its last axis, left to right.

    numpy's reduction over a short last axis runs one inner loop per output element, ~10x slower than
    n - 1 whole-array additions of the slices; for n < 8 its pairwise summation adds left to right too,
    so the values are the same (up to the sign of a zero sum).
    """
    n = x.shape[-1]
    if n > _SMALL_AXIS:
        return np.add.reduce(x, axis=-1)
    total = x[..., 0].copy()
    for j in range(1, n):
        total += x[..., j]
    return total


def max_last(x: np.ndarray) -> np.ndarray:
    """The maximum over x's last axis, (...,): as :func:`sum_last`, slice by slice for a short axis."""
    n = x.shape[-1]
    if n > _SMALL_AXIS:
        return np.maximum.reduce(x, axis=-1)
    top = x[..., 0].copy()
    for j in range(1, n):
        np.maximum(top, x[..., j], out=top)
    return top


class Layout:
    """Where each layer's weight ``(in, out)`` and bias ``(1, out)`` sit in a flat ``(S, P)`` array.

    ``sizes`` are the MLP's widths (input first); ``extra`` adds a trailing vector parameter (the
    continuous actor's log-std, ``(extra,)`` per member) after the layers.
    """

    def __init__(self, sizes: Sequence[int], extra: int = 0) -> None:
        self.sizes = tuple(int(s) for s in sizes)
        self.extra = int(extra)
        self._slices: list[tuple[int, int, int, int]] = []  # (weight start, bias start, in, out)
        offset = 0
        for n_in, n_out in zip(self.sizes[:-1], self.sizes[1:]):
            self._slices.append((offset, offset + n_in * n_out, n_in, n_out))
            offset += n_in * n_out + n_out
        self.extra_offset = offset
        self.size = offset + self.extra
        """P: parameters of one member."""

    def views(self, flat: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray | None]:
        """(weights (S, in, out) each, biases (S, 1, out) each, extra (S, extra) or None): views of
        ``flat`` (S, P), no copies."""
        stack = flat.shape[0]
        weights = [flat[:, w:b].reshape(stack, n_in, n_out) for w, b, n_in, n_out in self._slices]
        biases = [flat[:, b:b + n_out].reshape(stack, 1, n_out) for _, b, _, n_out in self._slices]
        extra = flat[:, self.extra_offset:self.size] if self.extra else None
        return weights, biases, extra

    def from_torch(self, net: nn.Sequential, extra: np.ndarray | None = None) -> np.ndarray:
        """One member's flat (P,) float32 parameters from a torch ``mlp`` (and the extra vector)."""
        linears = [m for m in net if isinstance(m, nn.Linear)]
        if [(m.in_features, m.out_features) for m in linears] != list(zip(self.sizes[:-1], self.sizes[1:])):
            raise ValueError(f"network layers {[(m.in_features, m.out_features) for m in linears]} do not "
                             f"match the layout's widths {self.sizes}")
        flat = np.zeros((1, self.size), dtype=np.float32)
        weights, biases, extra_view = self.views(flat)
        for m, w, b in zip(linears, weights, biases):
            w[0] = m.weight.detach().cpu().numpy().T
            b[0, 0] = m.bias.detach().cpu().numpy()
        if self.extra:
            assert extra is not None and extra_view is not None
            extra_view[0] = extra
        return flat[0]


class MLPCache(NamedTuple):
    """What the backward pass needs: the layers' inputs (``inputs[0]`` the observations (S, B, in)) and
    the ReLU masks of the hidden layers (S, B, width), 1 where the unit fired, else 0."""

    inputs: list[np.ndarray]
    masks: list[np.ndarray]


class Workspace:
    """Arrays kept from one call to the next, by name and shape.

    An update allocates and frees the same large (S, B, width) arrays at every minibatch step; glibc then
    returns their memory to the OS and page-faults it back in at the next step, which cost about 10% of
    a Hopper update here. Reusing them avoids that. A workspace's arrays are overwritten by the next
    call that uses the same workspace, so a forward pass's cache must be consumed (by the backward pass)
    before the next forward pass with the same workspace.
    """

    def __init__(self) -> None:
        self._arrays: dict[object, np.ndarray] = {}

    def get(self, key: object, shape: tuple[int, ...], dtype: np.dtype | type) -> np.ndarray:
        """An uninitialised array of this shape and dtype, the same one as the last call with ``key``
        when the shape and dtype match."""
        array = self._arrays.get(key)
        if array is None or array.shape != shape or array.dtype != dtype:
            array = self._arrays[key] = np.empty(shape, dtype=dtype)
        return array


def mlp_forward(weights: list[np.ndarray], biases: list[np.ndarray], x: np.ndarray,
                keep: bool = False, workspace: Workspace | None = None) -> tuple[np.ndarray, MLPCache | None]:
    """x (S, B, in) -> output (S, B, out): Linear layers with ReLU between them, as ``networks.mlp``.

    With ``keep`` the cache for :func:`mlp_backward` is returned too. With a ``workspace`` the hidden
    layers' arrays are the workspace's (the output is always a new array).
    """
    inputs: list[np.ndarray] = []
    masks: list[np.ndarray] = []
    last = len(weights) - 1
    for i, (w, b) in enumerate(zip(weights, biases)):
        if keep:
            inputs.append(x)
        shape = (*x.shape[:-1], w.shape[-1])
        z = np.matmul(x, w) if workspace is None or i == last else np.matmul(
            x, w, out=workspace.get(("z", i), shape, x.dtype))
        z += b
        if i < last:
            if keep:
                # ReLU as a multiply by a float 0/1 mask, which the backward pass needs anyway: cheaper
                # than np.maximum plus a mask, and than a multiply by a bool mask (cast chunk by chunk).
                # NaN stays NaN (NaN > 0 is False, 0 * NaN is NaN).
                mask = (np.empty(shape, dtype=z.dtype) if workspace is None
                        else workspace.get(("mask", i), shape, z.dtype))
                np.greater(z, 0.0, out=mask, casting="unsafe")
                z *= mask
                masks.append(mask)
            else:
                np.maximum(z, 0.0, out=z)
        x = z
    return x, (MLPCache(inputs, masks) if keep else None)


_ONES: dict[tuple[int, int, type], np.ndarray] = {}


def _ones_row(stack: int, rows: int, dtype: np.dtype) -> np.ndarray:
    """A cached (stack, 1, rows) array of ones: the bias gradient is ones @ d, one GEMM per member."""
    key = (stack, rows, np.dtype(dtype).type)
    ones = _ONES.get(key)
    if ones is None:
        ones = _ONES[key] = np.ones((stack, 1, rows), dtype=dtype)
    return ones


def mlp_backward(weights: list[np.ndarray], cache: MLPCache, d_out: np.ndarray,
                 grad_weights: list[np.ndarray], grad_biases: list[np.ndarray],
                 workspace: Workspace | None = None) -> None:
    """Writes d loss / d W (S, in, out) and d loss / d b (S, 1, out) of every layer into the given views,
    from d_out = d loss / d output (S, B, out). The input gradient of the first layer is not needed."""
    d = d_out
    ones = _ones_row(d.shape[0], d.shape[1], d.dtype)
    for i in range(len(weights) - 1, -1, -1):
        x = cache.inputs[i]
        np.matmul(x.transpose(0, 2, 1), d, out=grad_weights[i])
        np.matmul(ones, d, out=grad_biases[i])
        if i > 0:
            w_t = weights[i].transpose(0, 2, 1)
            d = np.matmul(d, w_t) if workspace is None else np.matmul(
                d, w_t, out=workspace.get(("d", i), x.shape, d.dtype))
            np.multiply(d, cache.masks[i - 1], out=d)


def mlp_deltas(weights: list[np.ndarray], cache: MLPCache, d_out: np.ndarray) -> list[np.ndarray]:
    """d loss / d (pre-activation output) of every layer, first layer first, (S, B, out_i) each, from
    d_out (S, B, out) as :func:`mlp_backward` propagates it. With a loss that is a sum over rows, row t's
    gradient of layer i is the outer product cache.inputs[i][:, t] x delta_i[:, t] (weights) and
    delta_i[:, t] (bias): the factored per-transition gradients of the gradient diagnostics."""
    deltas = [d_out]
    d = d_out
    for i in range(len(weights) - 1, 0, -1):
        d = np.matmul(d, weights[i].transpose(0, 2, 1))
        d *= cache.masks[i - 1]
        deltas.append(d)
    return deltas[::-1]


# ---------------------------------------------------------------------------------------- policy heads
class SurrogateStats(NamedTuple):
    """Per-member minibatch statistics, each (S,): the clipped surrogate loss (entropy bonus not
    included), the mean entropy, k1 KL = mean(old_logp - new_logp) and the clip fraction."""

    policy_loss: np.ndarray
    entropy: np.ndarray
    kl: np.ndarray
    clip_fraction: np.ndarray


def surrogate_grad(log_prob: np.ndarray, old_log_prob: np.ndarray, advantages: np.ndarray,
                   clip_coef: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """PPO's clipped surrogate on a minibatch, as the torch trainer computes it.

    log_prob, old_log_prob, advantages (S, B); clip_coef (S, 1) float64. Returns (policy_loss (S,),
    d policy_loss / d log_prob (S, B), k1 KL (S,), clip fraction (S,)).

    The gradient of min(s1, s2), s1 = r A, s2 = clamp(r) A, with respect to r is A where s1 < s2 (s1's
    branch) or where the clamp passes the gradient (r inside its closed bounds, exactly where
    clamp(r) == r; there s1 == s2), else 0. torch gives a tie s1 == s2 with r outside the bounds half the
    gradient (0.5 A); such a tie needs A = 0 (up to rounding), where both are 0.
    """
    n = log_prob.shape[1]
    dtype = log_prob.dtype
    log_ratio = log_prob - old_log_prob
    ratio = np.exp(log_ratio)
    # The bounds are Python floats 1 -+ clip cast to the tensor dtype, as torch's clamp takes them.
    clipped = np.minimum(np.maximum(ratio, (1.0 - clip_coef).astype(dtype)), (1.0 + clip_coef).astype(dtype))
    s1 = ratio * advantages
    s2 = clipped * advantages
    # Means as sums divided by n, as torch's mean.
    policy_loss = -(np.add.reduce(np.minimum(s1, s2), axis=1) / n)
    passes = np.logical_or(s1 < s2, clipped == ratio)
    # d/d log r = d/d r * r, and d policy_loss / d s = -1 / n: (r A) * passes * (-1 / n).
    d_log_prob = s1 * passes
    d_log_prob *= dtype.type(-1.0 / n)
    kl = -(np.add.reduce(log_ratio, axis=1) / n)
    ratio -= 1.0
    clip_fraction = (np.add.reduce(np.abs(ratio) > clip_coef.astype(dtype), axis=1) / n).astype(dtype)
    return policy_loss, d_log_prob, kl, clip_fraction


class CategoricalHead:
    """Categorical policy over the actor's logits (S, B, A); actions (S, B) int64."""

    @staticmethod
    def log_prob(logits: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """log pi(a | s), (S, B)."""
        log_probs = _log_softmax(logits)
        return sum_last(log_probs * (actions[..., None] == np.arange(logits.shape[-1])))

    @staticmethod
    def loss_grad(logits: np.ndarray, actions: np.ndarray, old_log_prob: np.ndarray, advantages: np.ndarray,
                  clip_coef: np.ndarray, ent_coef: np.ndarray) -> tuple[SurrogateStats, np.ndarray]:
        """Actor loss = policy_loss - ent_coef * mean entropy, per member; returns the statistics and
        d loss / d logits (S, B, A). clip_coef, ent_coef (S, 1) float64."""
        n = logits.shape[1]
        dtype = logits.dtype
        log_probs = _log_softmax(logits)
        probs = np.exp(log_probs)
        plogp = probs * log_probs
        entropy = -sum_last(plogp)  # (S, B)
        onehot = actions[..., None] == np.arange(logits.shape[-1])
        log_prob = sum_last(log_probs * onehot)  # the taken action's (the others add 0)
        policy_loss, d_log_prob, kl, clip_fraction = surrogate_grad(log_prob, old_log_prob, advantages,
                                                                    clip_coef)
        # d log p_a / d z_j = [j = a] - p_j;  d H / d z_j = -p_j (log p_j + H).
        d_entropy = (-ent_coef / n).astype(dtype)[..., None]  # (S, 1, 1): d loss / d H_i
        log_probs += entropy[..., None]
        log_probs *= d_entropy
        log_probs += d_log_prob[..., None]
        d_logits = np.multiply(probs, log_probs, out=probs)
        np.negative(d_logits, out=d_logits)
        d_logits += onehot * d_log_prob[..., None]
        mean_entropy = np.add.reduce(entropy, axis=1) / n
        stats = SurrogateStats(policy_loss, mean_entropy, kl, clip_fraction)
        return stats, d_logits


def _log_softmax(logits: np.ndarray) -> np.ndarray:
    shifted = logits - max_last(logits)[..., None]
    shifted -= np.log(sum_last(np.exp(shifted)))[..., None]
    return shifted


def log1m_tanh_sq(u: np.ndarray) -> np.ndarray:
    """log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), stable for large |u| (as networks.py).

    softplus is torch's: x itself above its threshold 20, else log1p(exp(x)), so that the value agrees
    with the torch actor's to rounding (the threshold's own error is exp(-20) ~ 2e-9).
    """
    x = -2.0 * u
    softplus = np.where(x > 20.0, x, np.log1p(np.exp(np.minimum(x, 20.0))))
    return 2.0 * (_LOG2 - u - softplus)


class TanhGaussianHead:
    """tanh-squashed Gaussian with a state-independent log-std, as ``networks.TanhGaussianActor``.

    means (S, B, A) from the actor's MLP; log_std (S, A), clamped to [-2, 2]; pre_tanh (S, B, A), the
    stored pre-squash samples u. ``squash`` (S, B) is sum_a log(1 - tanh(u_a)^2): it does not depend on
    the parameters, so it is computed once per rollout (:meth:`squash_term`).
    """

    @staticmethod
    def squash_term(pre_tanh: np.ndarray) -> np.ndarray:
        """sum over action dimensions of log(1 - tanh(u)^2), (S, B)."""
        return sum_last(log1m_tanh_sq(pre_tanh))

    @staticmethod
    def _gaussian(means: np.ndarray, log_std: np.ndarray, pre_tanh: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(sum_a log N(u_a; mean_a, std_a) (S, B), u - mean (S, B, A), var (S, 1, A), (u - mean)^2 / var
        (S, B, A)): torch's Normal.log_prob, -(u - mean)^2 / (2 var) - log std - log(2 pi) / 2, with log
        std the clamped parameter itself (torch takes log(exp(.)) of it)."""
        clamped = np.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)[:, None, :]
        scale = np.exp(clamped)
        var = scale * scale
        diff = pre_tanh - means
        q = diff * diff
        q /= var
        # -0.5 * q equals torch's -(diff^2) / (2 var) exactly: scaling by 2 is exact in floating point.
        gaussian = sum_last(-0.5 * q - clamped - _HALF_LOG_2PI)
        return gaussian, diff, var, q

    @classmethod
    def log_prob(cls, means: np.ndarray, log_std: np.ndarray, pre_tanh: np.ndarray, squash: np.ndarray,
                 log_half_range_sum: float) -> np.ndarray:
        """Log-density of the rescaled action the environment received, (S, B): the Gaussian's, minus the
        tanh log-det ``squash``, minus the bounds' log half-range."""
        gaussian = cls._gaussian(means, log_std, pre_tanh)[0]
        return gaussian - squash - log_half_range_sum

    @staticmethod
    def entropy(log_std: np.ndarray) -> np.ndarray:
        """Entropy of the pre-tanh Gaussian summed over action dimensions, (S,) (state-independent)."""
        log_std = np.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)
        return (0.5 + _HALF_LOG_2PI + log_std).sum(axis=-1)

    @classmethod
    def loss_grad(cls, means: np.ndarray, log_std: np.ndarray, pre_tanh: np.ndarray, squash: np.ndarray,
                  log_half_range_sum: float, old_log_prob: np.ndarray, advantages: np.ndarray,
                  clip_coef: np.ndarray, ent_coef: np.ndarray) -> tuple[SurrogateStats, np.ndarray, np.ndarray]:
        """Actor loss = policy_loss - ent_coef * entropy; returns the statistics, d loss / d means
        (S, B, A) and d loss / d log_std (S, A). clip_coef, ent_coef (S, 1) float64."""
        dtype = means.dtype
        gaussian, diff, var, q = cls._gaussian(means, log_std, pre_tanh)
        log_prob = gaussian - squash - log_half_range_sum
        policy_loss, d_log_prob, kl, clip_fraction = surrogate_grad(log_prob, old_log_prob, advantages,
                                                                    clip_coef)
        # d log N / d mean = (u - mean) / var;  d log N / d log_std = (u - mean)^2 / var - 1;
        # the entropy sum_a (0.5 + log(2 pi) / 2 + log_std_a) has d / d log_std_a = 1 in every row,
        # so the bonus -ent_coef * mean_rows(H) contributes -ent_coef.
        d_means = diff / var
        d_means *= d_log_prob[..., None]
        q -= 1.0
        d_log_std = np.matmul(d_log_prob[:, None, :], q)[:, 0, :]  # (S, A): the sum over the rows
        d_log_std -= ent_coef.astype(dtype)
        # clamp passes the gradient inside its closed bounds only.
        d_log_std *= (log_std >= LOG_STD_MIN) & (log_std <= LOG_STD_MAX)
        entropy = np.broadcast_to(cls.entropy(log_std).astype(dtype), policy_loss.shape)
        return SurrogateStats(policy_loss, entropy, kl, clip_fraction), d_means, d_log_std


def value_loss_grad(values: np.ndarray, returns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Critic loss mean((V - R)^2) per member, (S,), and its gradient d loss / d V (S, B)."""
    diff = values - returns
    loss = (diff * diff).mean(axis=1)
    diff *= values.dtype.type(2.0 / values.shape[1])
    return loss, diff


# ---------------------------------------------------------------------------------------- optimizer
def clip_grad_norm(grads: np.ndarray, max_norm: np.ndarray) -> np.ndarray:
    """torch's ``clip_grad_norm_`` per member: grads (S, P) scaled in place by min(1, max_norm /
    (norm + 1e-6)) where max_norm (S,) > 0 (0 disables clipping for that member). Returns the pre-clip
    global norms (S,), in the grads' dtype."""
    # One dot product per member (a BLAS call per member's row), so a member's norm does not depend on
    # how many members share the array (einsum picks its inner loop by the array's shape).
    norms = np.sqrt(np.matmul(grads[:, None, :], grads[:, :, None])[:, 0, 0])
    coef = np.minimum(max_norm / (norms + 1e-6), 1.0)
    coef = np.where(max_norm > 0, coef, 1.0).astype(grads.dtype)
    grads *= coef[:, None]
    return norms


class StackedAdam:
    """Adam / AdamW of torch (``torch.optim.Adam`` / ``AdamW``, amsgrad off) for S members at once.

    State per member: first and second moments (S, P) and the step count (S,). The update is torch's,
    operation for operation (decoupled weight decay param *= 1 - lr * wd first for AdamW, then
    m <- m + (1 - beta1)(g - m), v <- beta2 v + (1 - beta2) g g, param -= lr / (1 - beta1^t) *
    m / (sqrt(v) / sqrt(1 - beta2^t) + eps)); torch fuses some of it (its lerp is one FMA), so the
    results agree to float rounding, not bit for bit.
    """

    def __init__(self, stack: int, size: int, weight_decay: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8, dtype: type = np.float32) -> None:
        self.beta1, self.beta2 = betas
        self.eps = eps
        self.weight_decay = weight_decay
        self.exp_avg = np.zeros((stack, size), dtype=dtype)
        self.exp_avg_sq = np.zeros((stack, size), dtype=dtype)
        self.steps = np.zeros(stack, dtype=np.int64)
        self._scratch = Workspace()

    def step(self, params: np.ndarray, grads: np.ndarray, lr: np.ndarray, rows: np.ndarray | None = None) -> None:
        """One step of the members ``rows`` (all when None): params and grads (len(rows), P) hold those
        members' values (the full arrays when rows is None); lr (len(rows),) their learning rates.
        ``grads`` is used as scratch space."""
        dtype = params.dtype.type
        if rows is None:
            exp_avg, exp_avg_sq = self.exp_avg, self.exp_avg_sq
            self.steps += 1
            steps = self.steps
        else:
            exp_avg, exp_avg_sq = self.exp_avg[rows], self.exp_avg_sq[rows]
            self.steps[rows] += 1
            steps = self.steps[rows]
        lr = np.asarray(lr, dtype=np.float64)
        if self.weight_decay:
            params *= (1.0 - lr * self.weight_decay).astype(dtype)[:, None]
        # m <- m + (1 - beta1) (g - m): torch's lerp_ for a weight below 0.5.
        delta = np.subtract(grads, exp_avg, out=self._scratch.get("delta", grads.shape, grads.dtype))
        delta *= dtype(1.0 - self.beta1)
        exp_avg += delta
        exp_avg_sq *= dtype(self.beta2)
        np.multiply(grads, dtype(1.0 - self.beta2), out=delta)
        delta *= grads
        exp_avg_sq += delta
        # Bias corrections in double precision from the integer step count, as torch's Python floats.
        t = steps.astype(np.float64)
        step_size = (-(lr / (1.0 - self.beta1 ** t))).astype(dtype)[:, None]
        bias_correction2_sqrt = np.sqrt(1.0 - self.beta2 ** t).astype(dtype)[:, None]
        denom = np.sqrt(exp_avg_sq, out=grads)
        denom /= bias_correction2_sqrt
        denom += dtype(self.eps)
        np.divide(exp_avg, denom, out=delta)
        delta *= step_size
        params += delta
        if rows is not None:
            self.exp_avg[rows], self.exp_avg_sq[rows] = exp_avg, exp_avg_sq

    def keep(self, rows: np.ndarray) -> None:
        """Drop every member not in ``rows`` (the stack shrinks when a member stops)."""
        self.exp_avg = self.exp_avg[rows]
        self.exp_avg_sq = self.exp_avg_sq[rows]
        self.steps = self.steps[rows]
