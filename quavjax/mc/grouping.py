"""Blocks of samples of like stiffness for the shared-step solver (``Dopri5(group_by="stiffness")``).

The shared step (quavjax/kernel.py) takes one step size per block: the largest scaled error over
the block decides, so a block takes about the steps of its stiffest sample. On the paper's
workload (scalar law, random kappa1 in [1, 30], kappa2 in [2, 20]) a sample alone takes 280 steps
at rtol 1e-4 (median of 256; 459 at most; 7.3 kappa1 + 10.1 kappa2 + 43 explains 94 % of the
variance: the steps are stability-bound), a random block of 1,024 takes 466. Ordering the batch
so that each block holds samples of like stiffness lets most blocks take far fewer steps (an
ad-hoc run, N = 16,384: 333 on average for blocks of 1,024, 324 for 256; benchmarks/
time_to_answer.py, N = 1e4 and 1e5: 339-342 against 467-470).

Stiffness [choice]: the spectral radius rho of the closed loop's Jacobian J = d(dy/dt)/dy at t = 0
and the initial state, per sample: any model, law, basis and disturbance (it is the vector field
the solver steps). On 256 samples of that workload rho correlates 0.96 with a lone sample's
step count, and blocks of 32 sorted by it would take 329 steps on average (the largest lone
count in each; sorted by those counts themselves: 302; by the Gershgorin bound: 335; random:
446). It is estimated as ||J^16||_F^(1/16) (Gelfand's formula: >= rho, and -> rho as the power
grows; on those samples 1.04-1.27 rho, correlation 0.996, blocks of 32: 327), by four products
of the small Jacobian written as broadcast sums: 28 ms per 16,384 samples (an eigenvalue solve
in LAPACK took 15 ms per 4,096, and XLA CPU's batched 7x7 dot 85 ms per 16,384). Non-finite
values sort last.

The order: samples sorted by stiffness (stable: ties keep their order), cut into blocks of
``block`` consecutive samples; each chunk takes the next chunk-size share of them, and within a
chunk the full blocks are dealt round-robin to the devices (device d gets blocks d, d + D, ...,
so every device gets a like mix and none waits on the others), a short last block kept last. A
block's members therefore depend only on the batch and the block size, not on the chunk size or
the device count, so the results are bitwise independent of both, as for the given order.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from .. import sim
from ..params import Params

_PIECE = 4096  # samples per Jacobian call (one compiled shape for every batch size)


_SQUARINGS = 4  # the spectral radius as ||J^16||_F^(1/16) (module docstring)


@functools.partial(jax.jit, static_argnames=("model", "law"))
def _spectral_radius(params, setup, *, model, law):
    """Per sample: ||J^16||_F^(1/16) of the Jacobian J at t = 0 (Gelfand's formula, four squarings,
    each renormalised: log rho ~ sum_i log ||A_i||_F / 2^i), within a factor n^(1/16) of rho."""
    def one(p):
        y0 = sim.initial_state(p, setup.basis, law, model=model, setup=setup)
        flat, unravel = ravel_pytree(y0)
        t0 = jnp.zeros((), flat.dtype)

        def rate(z):
            return ravel_pytree(sim.signals_and_rate(t0, unravel(z), p, setup, model=model, law=law)[1])[0]

        a = jax.jacfwd(rate)(flat)
        log_rho = jnp.zeros((), flat.dtype)
        for i in range(_SQUARINGS + 1):
            if i:  # a @ a as a broadcast sum: XLA CPU's batched 7x7 dot is slower
                a = jnp.sum(a[:, :, None] * a[None, :, :], axis=1)
            s = jnp.sqrt(jnp.sum(a * a))
            a = a / jnp.where(s > 0, s, 1.0)
            log_rho = log_rho + jnp.log(s) / 2.0**i
        return jnp.exp(log_rho)

    return jax.vmap(one)(params)


def stiffness(host: dict, setup, *, model: str, law: str, dtype) -> np.ndarray:
    """(n,) float64: each sample's closed-loop spectral radius estimate at t = 0 (+inf where it is
    not finite). host: {Params field: array with the sample axis} (engine._host_batch)."""
    n = len(next(iter(host.values())))
    out = np.empty(n, np.float64)
    for lo in range(0, n, _PIECE):
        idx = np.minimum(np.arange(lo, lo + _PIECE), n - 1)  # pad by repeating the last row
        p = Params(**{f: np.asarray(v[idx], dtype=dtype) for f, v in host.items()})
        rho = np.asarray(_spectral_radius(p, setup, model=model, law=law), np.float64)[: min(_PIECE, n - lo)]
        out[lo:lo + len(rho)] = np.where(np.isfinite(rho), rho, np.inf)
    return out


def block_order(key: np.ndarray, *, chunk: int, block: int, n_devices: int) -> np.ndarray:
    """The run order (a permutation of range(n): run row r holds sample order[r]) for the sort
    key ``key`` (module docstring). chunk is a whole number of blocks (runner.chunk_layout)."""
    n = len(key)
    ranked = np.argsort(np.nan_to_num(np.asarray(key, np.float64), nan=np.inf), kind="stable")
    order = []
    for lo in range(0, n, chunk):
        rows = ranked[lo:min(lo + chunk, n)]
        n_full = len(rows) // block
        full = [rows[b * block:(b + 1) * block] for b in range(n_full)]
        dealt = [blk for d in range(n_devices) for blk in full[d::n_devices]]
        order.extend(dealt)
        order.append(rows[n_full * block:])  # the short last block (may be empty) stays last
    return np.concatenate(order).astype(np.int64) if order else np.zeros(0, np.int64)


def block_members(order: np.ndarray, *, chunk: int, block: int) -> list:
    """The samples of each block of a run in the order ``order`` (block_order's, or
    np.arange(n) for the given order), as simulate_batch cuts its chunks into blocks: a list of
    index arrays, block after block (a chunk's short last block holds fewer samples; its padding
    repeats a member, which no step-size decision can tell apart)."""
    n = len(order)
    out = []
    for lo in range(0, n, chunk):
        hi = min(lo + chunk, n)
        out.extend(order[b:min(b + block, hi)] for b in range(lo, hi, block))
    return out


def home_blocks(host: dict, idx, setup, *, model: str, law: str, dtype, block: int) -> tuple[list, list]:
    """The blocks that hold the samples idx in a group_by="stiffness" run of the batch ``host``
    ({field: array with the sample axis}, engine._host_batch) with blocks of ``block`` (their
    members depend on the batch and the block size only): (the distinct blocks, each an index
    array; for each sample of idx, which of them holds it), so that an accuracy check can solve
    each sample in the company the run gave it."""
    n = len(next(iter(host.values())))
    block = int(min(block, n))
    key = stiffness(host, setup, model=model, law=law, dtype=dtype)
    chunk = -(-n // block) * block  # one chunk: the blocks' members are the same for any chunk
    members = block_members(block_order(key, chunk=chunk, block=block, n_devices=1), chunk=chunk, block=block)
    where = {int(s): b for b, m in enumerate(members) for s in m}
    used = sorted({where[int(s)] for s in idx})
    return [members[b] for b in used], [used.index(where[int(s)]) for s in idx]
