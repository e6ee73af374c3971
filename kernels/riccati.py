"""Differentiable continuous algebraic Riccati equation and the LQR feedback of the ORT law (32), docs/model.md §6.

Pure JAX, single input. The forward solve (matrix-sign iteration on the Hamiltonian) runs under stop_gradient;
``newton`` Kleinman steps follow, and since Newton's map has zero derivative in P at the solution, the gradient of
the last step is the exact derivative of P (implicit function theorem).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def care(A, B, Q, R, iters=40, newton=2):
    """Stabilising P of the CARE A'P + PA - P B R^-1 B' P + Q = 0 (LQR of eq. 32), differentiable in A, B, Q, R."""
    n = A.shape[0]
    In = jnp.eye(n, dtype=A.dtype)
    Hm = jnp.block([[A, -jnp.outer(B, B) / R], [-Q, -A.T]])

    def sign_step(_, Z):  # matrix sign with determinant scaling
        c = jnp.abs(jnp.linalg.det(Z)) ** (-1.0 / (2 * n))
        return 0.5 * (c * Z + jnp.linalg.inv(Z) / c)

    W = jax.lax.stop_gradient(jax.lax.fori_loop(0, iters, sign_step, jax.lax.stop_gradient(Hm)))
    M = jnp.concatenate([W[:n, n:], W[n:, n:] + In])
    N = -jnp.concatenate([W[:n, :n] + In, W[n:, :n]])
    P = jnp.linalg.solve(M.T @ M, M.T @ N)
    P = jax.lax.stop_gradient(0.5 * (P + P.T))
    for _ in range(newton):  # Kleinman: (A - B K)' X + X (A - B K) = -(Q + K' R K), K = R^-1 B' P
        K = B @ P / R
        Acl = A - jnp.outer(B, K)
        L = jnp.kron(In, Acl.T) + jnp.kron(Acl.T, In)
        rhs = -(Q + R * jnp.outer(K, K))
        P = jnp.linalg.solve(L, rhs.reshape(-1)).reshape(n, n)
        P = 0.5 * (P + P.T)
    return P


def lqr_gain_jnp(A, B, Q, R):
    """LQR feedback of eq. (32) in the paper's sign, delta = G x with G = -R^-1 B' P (P from ``care``)."""
    return -(B @ care(A, B, Q, R)) / R
