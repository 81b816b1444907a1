"""Compiled (Numba) normal equations of one plane-to-plane (GICP) step.

With plane-like covariances Cᵢ = s² (I − (1 − ε) nᵢ nᵢᵀ), each pair's Mahalanobis matrix is the
inverse of a sum of two such 3×3 matrices; the NumPy version builds a dozen N×3×3 temporaries
for it, this kernel one pass with a closed-form inverse (the registration benchmark showed
the step at 2 ms for 2000 pairs in NumPy). Import fails cleanly where Numba is missing.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..compiled import deferring_interrupts

KERNEL_CODES = {"none": 0, "huber": 1, "cauchy": 2, "tukey": 3, "welsch": 4}


@njit(cache=True)
def gicp_normal_equations(pc, d, ns, nq, w, s2, eps, kernel, kscale):  # pragma: no cover
    """Σ wᵢ JᵢᵀMᵢJᵢ (6×6), −Σ wᵢ JᵢᵀMᵢdᵢ (6) and the Mahalanobis lengths dᵢᵀMᵢdᵢ, for
    Jᵢ = [[pᵢ]×, −I] and Mᵢ = (s²(2I − (1 − ε)(nsᵢnsᵢᵀ + nqᵢnqᵢᵀ)))⁻¹; ``kernel`` (see
    :data:`KERNEL_CODES`) reweights by the length sqrt(dᵀMd · s²) at scale ``kscale``."""
    n = pc.shape[0]
    A = np.zeros((6, 6))
    b = np.zeros(6)
    maha = np.empty(n)
    C = np.empty((3, 3))
    M = np.empty((3, 3))
    J = np.empty((3, 6))
    MJ = np.empty((3, 6))
    k = 1.0 - eps
    for i in range(n):
        for r in range(3):
            for c in range(3):
                C[r, c] = s2 * (
                    (2.0 if r == c else 0.0) - k * (ns[i, r] * ns[i, c] + nq[i, r] * nq[i, c])
                )
        # Closed-form inverse of the symmetric 3×3.
        a00 = C[1, 1] * C[2, 2] - C[1, 2] * C[2, 1]
        a01 = C[0, 2] * C[2, 1] - C[0, 1] * C[2, 2]
        a02 = C[0, 1] * C[1, 2] - C[0, 2] * C[1, 1]
        det = C[0, 0] * a00 + C[1, 0] * a01 + C[2, 0] * a02
        M[0, 0] = a00 / det
        M[0, 1] = a01 / det
        M[0, 2] = a02 / det
        M[1, 0] = M[0, 1]
        M[1, 1] = (C[0, 0] * C[2, 2] - C[0, 2] * C[2, 0]) / det
        M[1, 2] = (C[0, 2] * C[1, 0] - C[0, 0] * C[1, 2]) / det
        M[2, 0] = M[0, 2]
        M[2, 1] = M[1, 2]
        M[2, 2] = (C[0, 0] * C[1, 1] - C[0, 1] * C[1, 0]) / det
        m = 0.0
        for r in range(3):
            for c in range(3):
                m += d[i, r] * M[r, c] * d[i, c]
        maha[i] = m
        wi = w[i]
        if kernel != 0:
            a = np.sqrt(max(m, 0.0) * s2) / kscale
            if kernel == 1:
                wi *= 1.0 if a <= 1.0 else 1.0 / a
            elif kernel == 2:
                wi *= 1.0 / (1.0 + a * a)
            elif kernel == 3:
                wi *= (1.0 - a * a) ** 2 if a < 1.0 else 0.0
            else:
                wi *= np.exp(-0.5 * a * a)
        x, y, z = pc[i, 0], pc[i, 1], pc[i, 2]
        # J = [[p]x, -I]
        J[0, 0], J[0, 1], J[0, 2] = 0.0, -z, y
        J[1, 0], J[1, 1], J[1, 2] = z, 0.0, -x
        J[2, 0], J[2, 1], J[2, 2] = -y, x, 0.0
        for r in range(3):
            for c in range(3):
                J[r, 3 + c] = -1.0 if r == c else 0.0
        for r in range(3):
            for c in range(6):
                s = 0.0
                for t in range(3):
                    s += M[r, t] * J[t, c]
                MJ[r, c] = s
        for r in range(6):
            for c in range(6):
                s = 0.0
                for t in range(3):
                    s += J[t, r] * MJ[t, c]
                A[r, c] += wi * s
            s = 0.0
            for t in range(3):
                s += MJ[t, r] * d[i, t]
            b[r] -= wi * s
    return A, b, maha


# Ctrl-C while a kernel runs is raised when it returns (see slscan.compiled).
gicp_normal_equations = deferring_interrupts(gicp_normal_equations)
