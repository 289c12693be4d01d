"""Newmark average-acceleration integrators (γ = 1/2, β = 1/4): the baselines PIM is measured against.

Both integrate ``M a + C v + K u = f(t)`` from rest, with the load sampled at the steps:
:func:`newmark_modal` for uncoupled modal equations (vectorised over modes), :func:`newmark_fe` for
full sparse FE matrices (one sparse LU of the effective stiffness, then one solve per step).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

GAMMA = 0.5
BETA = 0.25


def newmark_modal(omega: np.ndarray, zeta: np.ndarray, load: np.ndarray, dt: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ξ'' + 2ζωξ' + ω²ξ = p(t) for every mode; ``load`` (nt, m) sampled at t = k·dt.

    Returns (ξ, ξ', ξ'') each (nt, m).
    """
    omega = np.asarray(omega, float)
    zeta = np.broadcast_to(np.asarray(zeta, float), omega.shape)
    p = np.asarray(load, float)
    nt, m = p.shape
    c, k = 2 * zeta * omega, omega**2
    a0, a1 = 1 / (BETA * dt**2), GAMMA / (BETA * dt)
    k_eff = k + a0 + a1 * c
    u = np.zeros((nt, m))
    v = np.zeros((nt, m))
    a = np.zeros((nt, m))
    a[0] = p[0]
    for n in range(nt - 1):
        rhs = (p[n + 1] + a0 * u[n] + dt / (BETA * dt**2) * v[n] + (1 / (2 * BETA) - 1) * a[n]
               + c * (a1 * u[n] + (GAMMA / BETA - 1) * v[n] + dt * (GAMMA / (2 * BETA) - 1) * a[n]))
        u[n + 1] = rhs / k_eff
        a[n + 1] = a0 * (u[n + 1] - u[n]) - v[n] / (BETA * dt) - (1 / (2 * BETA) - 1) * a[n]
        v[n + 1] = v[n] + dt * ((1 - GAMMA) * a[n] + GAMMA * a[n + 1])
    return u, v, a


def newmark_fe(K: sp.spmatrix, M: sp.spmatrix, C: sp.spmatrix | None, load: Callable[[int], np.ndarray],
               n_steps: int, dt: float, record: Callable[[np.ndarray, np.ndarray, np.ndarray], None] | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Direct integration of the full FE system from rest.

    ``load(k)`` returns the nodal force vector (n_dof,) at step k; ``record(u, v, a)`` is called at every
    step (to keep only the outputs needed). Returns the final (u, v, a).
    """
    K = sp.csc_matrix(K)
    M = sp.csc_matrix(M)
    C = sp.csc_matrix(K.shape) if C is None else sp.csc_matrix(C)
    a0, a1 = 1 / (BETA * dt**2), GAMMA / (BETA * dt)
    lu = spla.splu((K + a0 * M + a1 * C).tocsc())
    n = K.shape[0]
    u = np.zeros(n)
    v = np.zeros(n)
    f0 = load(0)
    a = spla.splu(M).solve(f0) if np.any(f0) else np.zeros(n)
    if record:
        record(u, v, a)
    for k in range(1, n_steps):
        rhs = (load(k) + M @ (a0 * u + v / (BETA * dt) + (1 / (2 * BETA) - 1) * a)
               + C @ (a1 * u + (GAMMA / BETA - 1) * v + dt * (GAMMA / (2 * BETA) - 1) * a))
        u_new = lu.solve(rhs)
        a_new = a0 * (u_new - u) - v / (BETA * dt) - (1 / (2 * BETA) - 1) * a
        v = v + dt * ((1 - GAMMA) * a + GAMMA * a_new)
        u, a = u_new, a_new
        if record:
            record(u, v, a)
    return u, v, a
