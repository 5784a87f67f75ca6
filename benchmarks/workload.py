"""The benchmark workload (issue 3, part 7): the paper's closed loop (scalar law, intermediary
model, helix reference, 16-centre diagonal basis) with random
kappa1 ~ U[1, 30], kappa2 ~ U[2, 20], K ~ U[0, 1]^3, p0 ~ U[-1, 1]^3, v0 ~ U[-1, 1]^3,
psi0 ~ U[0, 1]; every other field at the paper's value.

Plain NumPy so that every method (quavjax, NumPy, SciPy, diffrax) gets the same numbers.
"""

from __future__ import annotations

import numpy as np

RANGES = {
    "kappa1": (1.0, 30.0),
    "kappa2": (2.0, 20.0),
    "K": (0.0, 1.0),
    "p0": (-1.0, 1.0),
    "v0": (-1.0, 1.0),
    "psi0": (0.0, 1.0),
}
VECTOR = ("K", "p0", "v0")


def sample_numpy(n: int, seed: int = 0) -> dict:
    """{field: array (n,) or (n, 3)} for the random fields; float64."""
    rng = np.random.default_rng(seed)
    out = {}
    for name, (lo, hi) in RANGES.items():
        shape = (n, 3) if name in VECTOR else (n,)
        out[name] = rng.uniform(lo, hi, size=shape)
    return out


def params_batch(n: int, seed: int = 0, dtype=None):
    """The workload as a quavjax Params batch (leading axis n)."""
    import jax.numpy as jnp

    from quavjax.params import broadcast_batch, paper_params

    dtype = dtype or jnp.result_type(float)
    base = broadcast_batch(paper_params(), n)
    draws = sample_numpy(n, seed)
    return base.replace(**{k: jnp.asarray(v, dtype) for k, v in draws.items()}).as_arrays(dtype)
