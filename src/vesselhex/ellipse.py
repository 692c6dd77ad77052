"""Minimum-volume enclosing ellipse/ellipsoid (MVEE) of a point set.

Two solvers, both on the convex-hull vertices only (the MVEE of a set is the MVEE of its hull):

- Khachiyan's algorithm on the lifted points q_i = (x_i, 1) (REFERENCE.md section 3), with
  Todd-Yildirim "away" steps. It is first order: when many hull points are nearly active (a
  densely sampled, slightly noisy ellipse - exactly what a lumen cross-section looks like) it
  needs 10^5+ iterations for tol = 1e-7.
- A primal log-barrier Newton method on the ellipse {x : |M x + b| <= 1} (M symmetric positive
  definite, d(d+1)/2 + d unknowns): about 50-150 Newton steps whatever the point set, each
  O(n_hull d^4) flops.

method="auto" (default) runs Khachiyan with a small iteration budget and hands over to the
Newton solver when it has not converged.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from vesselhex.errors import InputError, OptionError


@dataclass(frozen=True)
class Ellipse:
    """The ellipsoid {x : (x - centre)^T A (x - centre) <= 1} in d dimensions.

    centre:    (d,)   float64.
    A:         (d, d) float64 symmetric positive definite shape matrix (units^-2).
    semi_axes: (d,)   semi-axis lengths, descending (same units as the points).
    axes:      (d, d) unit directions, column k belongs to semi_axes[k]; det(axes) = +1.
    """

    centre: np.ndarray
    A: np.ndarray
    semi_axes: np.ndarray
    axes: np.ndarray

    @property
    def dim(self) -> int:
        return int(self.centre.shape[0])

    @property
    def aspect_ratio(self) -> float:
        """Largest over smallest semi-axis (>= 1)."""
        return float(self.semi_axes[0] / self.semi_axes[-1])

    def level(self, points: np.ndarray) -> np.ndarray:
        """(n,) value of (x - c)^T A (x - c) for points (n, d): <= 1 inside or on the ellipse."""
        r = np.asarray(points, dtype=np.float64) - self.centre
        return np.einsum("ni,ij,nj->n", r, self.A, r)

    def contains(self, points: np.ndarray, rtol: float = 1e-12) -> np.ndarray:
        """(n,) bool: the points are inside or on the ellipse (relative tolerance rtol)."""
        return self.level(points) <= 1.0 + rtol

    def boundary(self, n: int = 64) -> np.ndarray:
        """(n, 2) points on a 2-D ellipse, counter-clockwise, uniform in the parametric angle."""
        if self.dim != 2:
            raise InputError("Ellipse.boundary is defined for 2-D ellipses only")
        t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
        local = np.stack([self.semi_axes[0] * np.cos(t), self.semi_axes[1] * np.sin(t)], axis=1)
        return self.centre + local @ self.axes.T

    @property
    def volume(self) -> float:
        """Area (d = 2) / volume (d = 3) / d-volume of the ellipsoid."""
        from math import gamma, pi

        d = self.dim
        return float(pi ** (d / 2) / gamma(d / 2 + 1) * np.prod(self.semi_axes))


def _khachiyan(P: np.ndarray, tol: float, max_iter: int) -> tuple[np.ndarray, bool]:
    """Weights u (N,) of the MVEE of the columns of P (d, N) by Khachiyan + away steps, converged?"""
    d, N = P.shape
    n = d + 1
    Q = np.vstack([P, np.ones((1, N))])
    u = np.full(N, 1.0 / N)
    for _ in range(max_iter):
        X = (Q * u) @ Q.T
        w = np.einsum("in,in->n", Q, np.linalg.solve(X, Q))
        j = int(np.argmax(w))
        support = u > 0.0
        wk = np.where(support, w, np.inf)
        k = int(np.argmin(wk))
        eps_plus = w[j] / n - 1.0
        eps_minus = 1.0 - wk[k] / n
        if max(eps_plus, eps_minus) <= tol:
            return u, True
        if eps_plus >= eps_minus:
            step = (w[j] - n) / (n * (w[j] - 1.0))
            u *= 1.0 - step
            u[j] += step
        else:
            # away step: take weight off the least-constraining support point (may drop it)
            step = max((wk[k] - n) / (n * (wk[k] - 1.0)), -u[k] / (1.0 - u[k]))
            u *= 1.0 - step
            u[k] += step
            if u[k] < 1e-300:
                u[k] = 0.0
    return u, False


def _sym_basis(d: int) -> np.ndarray:
    """(d(d+1)/2, d, d) basis of symmetric matrices, ordered like np.triu_indices(d)."""
    iu = np.triu_indices(d)
    E = np.zeros((iu[0].size, d, d))
    a = np.arange(iu[0].size)
    E[a, iu[0], iu[1]] = 1.0
    E[a, iu[1], iu[0]] = 1.0
    return E


def _barrier_newton(Y: np.ndarray, gap: float, mu: float = 8.0, max_newton: int = 2000):
    """MVEE of rows of Y (N, d) by a log-barrier path-following Newton method.

    Minimises -log det M subject to |M y_i + b|^2 <= 1; stops when the barrier duality-gap bound
    N / t is below `gap` (absolute, on log det M). Returns (centre (d,), A (d, d)).
    """
    N, d = Y.shape
    E = _sym_basis(d)
    pm = E.shape[0]
    p = pm + d
    J = np.empty((N, d, p))  # r_i = M y_i + b = J_i theta
    J[:, :, :pm] = np.einsum("akl,nl->nka", E, Y)
    J[:, :, pm:] = np.eye(d)
    Jflat = J.reshape(N * d, p)
    iu = np.triu_indices(d)

    def unpack(th: np.ndarray) -> np.ndarray:
        M = np.zeros((d, d))
        M[iu] = th[:pm]
        return M + M.T - np.diag(np.diag(M))

    def phi(th: np.ndarray, t: float) -> float:
        M = unpack(th)
        try:
            Lc = np.linalg.cholesky(M)
        except np.linalg.LinAlgError:
            return np.inf
        r = (Jflat @ th).reshape(N, d)
        g = 1.0 - np.einsum("nk,nk->n", r, r)
        if np.any(g <= 0.0):
            return np.inf
        return -t * 2.0 * np.log(np.diag(Lc)).sum() - np.log(g).sum()

    c0 = Y.mean(axis=0)
    R = 1.05 * np.sqrt(((Y - c0) ** 2).sum(axis=1).max())
    theta = np.concatenate([(np.eye(d) / R)[iu], -c0 / R])
    t = 1.0
    steps = 0
    while True:
        for _ in range(100):
            M = unpack(theta)
            Mi = np.linalg.inv(M)
            r = (Jflat @ theta).reshape(N, d)
            g = 1.0 - np.einsum("nk,nk->n", r, r)
            Jr = np.einsum("nkp,nk->np", J, r)
            grad = 2.0 * (Jr / g[:, None]).sum(axis=0)
            grad[:pm] -= t * np.einsum("kl,akl->a", Mi, E)
            H = 2.0 * (Jflat.T * np.repeat(1.0 / g, d)) @ Jflat + 4.0 * (Jr.T / g**2) @ Jr
            H[:pm, :pm] += t * np.einsum("kl,alm,mn,bnk->ab", Mi, E, Mi, E)
            try:
                dx = -np.linalg.solve(H, grad)
            except np.linalg.LinAlgError:  # ill-conditioned at the very end: keep the feasible iterate
                steps = max_newton + 1
                break
            dec = -grad @ dx
            steps += 1
            if dec < 1e-9 or steps > max_newton:
                break
            f0 = phi(theta, t)
            s = 1.0
            while phi(theta + s * dx, t) > f0 - 0.25 * s * dec:
                s *= 0.5
                if s < 1e-8:  # no progress left at this precision: the centre is found
                    break
            if s < 1e-8:
                break
            theta = theta + s * dx
        if N / t < gap or steps > max_newton:
            break
        t *= mu
    M = unpack(theta)
    return -np.linalg.solve(M, theta[pm:]), M @ M


def mvee(points: np.ndarray, tol: float = 1e-7, method: str = "auto", max_iter: int | None = None) -> Ellipse:
    """Minimum-volume enclosing ellipse (d = 2) or ellipsoid of points (n, d).

    tol: optimality. Khachiyan stops when every hull point satisfies q^T X^-1 q <= (d+1)(1+tol)
    and every support point >= (d+1)(1-tol) (Todd-Yildirim); the Newton solver stops when its
    duality-gap bound on log(volume) is below tol.
    method: "auto" (Khachiyan, then Newton if Khachiyan has not converged within max_iter,
    default 50 iterations), "khachiyan" (default max_iter 100000) or "newton".
    Every input point is inside the returned ellipse:
    after convergence A is scaled down if any point has (x - c)^T A (x - c) > 1.
    Raises InputError for fewer than d + 1 points, non-finite values, or points in a lower
    dimensional subspace (e.g. all collinear in 2-D).
    """
    X = np.asarray(points, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] < 1:
        raise InputError(f"mvee needs an (n, d) array of points, got shape {X.shape}")
    n, d = X.shape
    if n < d + 1:
        raise InputError(f"mvee needs at least {d + 1} points in {d}-D, got {n}")
    if not np.all(np.isfinite(X)):
        raise InputError("mvee: points contain NaN or infinite values")
    # shift/scale for conditioning; undone at the end
    shift = X.mean(axis=0)
    scale = float(np.abs(X - shift).max())
    if scale == 0.0:
        raise InputError("mvee: all points coincide")
    Y = (X - shift) / scale
    sv = np.linalg.svd(Y, compute_uv=False)
    if sv[-1] <= 1e-10 * sv[0]:
        raise InputError(f"mvee: the points are degenerate (they lie in a subspace of dimension < {d}, e.g. collinear)")
    if d == 1:
        H = Y
    else:
        try:
            H = Y[ConvexHull(Y).vertices]
        except QhullError as exc:
            raise InputError(f"mvee: degenerate point set (convex hull failed: {str(exc).splitlines()[0]})") from exc
    if method not in ("auto", "khachiyan", "newton"):
        raise OptionError(f"mvee: unknown method {method!r} (use 'auto', 'khachiyan' or 'newton')")
    if max_iter is None:
        max_iter = 100_000 if method == "khachiyan" else 50
    converged = False
    if method != "newton":
        P = H.T
        u, converged = _khachiyan(P, tol, max_iter)
        c = P @ u
        S = (P * u) @ P.T - np.outer(c, c)
        A = np.linalg.inv(S) / d
    if method == "newton" or (method == "auto" and not converged):
        c, A = _barrier_newton(H, gap=tol)
    A = 0.5 * (A + A.T)
    r = Y - c
    worst = float(np.einsum("ni,ij,nj->n", r, A, r).max())
    if worst > 1.0:
        A = A / (worst * (1.0 + 1e-14))
    # back to input units
    A = A / scale**2
    centre = shift + scale * c
    evals, evecs = np.linalg.eigh(A)  # ascending eigenvalues -> descending semi-axes
    semi = 1.0 / np.sqrt(evals)
    # deterministic signs: largest component of each direction positive, then right-handed
    big = np.argmax(np.abs(evecs), axis=0)
    evecs = evecs * np.sign(evecs[big, np.arange(d)])
    if d > 1 and np.linalg.det(evecs) < 0:
        evecs[:, -1] *= -1.0
    return Ellipse(centre=centre, A=A, semi_axes=semi, axes=evecs)
