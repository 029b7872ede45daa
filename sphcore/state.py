"""ParticleState: the user's view of the particle arrays, and the checks every input passes.

Inside a Simulation the arrays live in cell-sorted order as (N, 3) blocks (z = 0 in 2D) in the run
precision, with positions relative to the domain's lower corner (a local origin, so float32 keeps
its digits far from the coordinate origin, as DualSPHysics and GPUSPH do).  ParticleState turns
that back into what a user expects: absolute float64 positions of shape (N, dim), and a stable
``id`` that maps the current order back to the input order.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FLUID = 0
WALL = 1


@dataclass
class ParticleState:
    x: np.ndarray      # (N, dim) absolute positions, float64
    v: np.ndarray      # (N, dim)
    rho: np.ndarray    # (N,)
    p: np.ndarray      # (N,)
    mass: np.ndarray   # (N,)
    mu: np.ndarray     # (N,) dynamic viscosity
    kind: np.ndarray   # (N,) int8: 0 fluid, 1 wall
    id: np.ndarray     # (N,) int64: index of the particle in the input arrays

    @property
    def n(self) -> int:
        return len(self.rho)

    def by_id(self) -> "ParticleState":
        """The same state with its rows sorted by id: row k is input particle k while every particle is in
        the run; once some have been excluded (left the domain) the rows skip their ids (``id`` says which)."""
        order = np.argsort(self.id, kind="stable")
        return ParticleState(**{k: getattr(self, k)[order] for k in self.__dataclass_fields__})


def validate_particles(arrays: dict, dim: int, lo, hi, periodic) -> dict:
    """Coerce and check particle arrays; errors name the field and the limit."""
    x = np.asarray(arrays["x"], dtype=np.float64)
    if x.ndim != 2 or (x.shape[0] > 0 and x.shape[1] != dim):
        raise ValueError(f"particles.x must have shape (N, {dim}), got {x.shape}")
    x = x.reshape(-1, dim)
    n = x.shape[0]
    out = {"x": x}
    for key, shape in (("v", (n, dim)), ("rho", (n,)), ("mass", (n,)), ("mu", (n,))):
        a = np.asarray(arrays[key], dtype=np.float64)
        if a.shape != shape:
            raise ValueError(f"particles.{key} must have shape {shape}, got {a.shape}")
        out[key] = a
    kind = np.asarray(arrays["kind"])
    if kind.shape != (n,):
        raise ValueError(f"particles.kind must have shape ({n},), got {kind.shape}")
    if n and not np.isin(kind, (FLUID, WALL)).all():
        raise ValueError("particles.kind must be 0 (fluid) or 1 (wall)")
    out["kind"] = kind.astype(np.int8)
    for key in ("x", "v", "rho", "mass", "mu"):
        bad = ~np.isfinite(out[key])
        if bad.any():
            idx = int(np.argwhere(bad)[0][0])
            raise ValueError(f"particles.{key} must be finite (particle {idx} is {out[key][idx]})")
    for key in ("rho", "mass"):
        if n and out[key].min() <= 0:
            idx = int(np.argmin(out[key]))
            raise ValueError(f"particles.{key} must be > 0 (particle {idx} has {out[key][idx]})")
    if n and out["mu"].min() < 0:
        raise ValueError("particles.mu (viscosity) must be >= 0")
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    for a in range(dim):
        if a in periodic:
            continue
        outside = (x[:, a] < lo[a]) | (x[:, a] > hi[a])
        if outside.any():
            idx = int(np.argmax(outside))
            raise ValueError(
                f"particles.x: particle {idx} lies outside the domain on axis {a} "
                f"({x[idx, a]} not in [{lo[a]}, {hi[a]}])"
            )
    return out
