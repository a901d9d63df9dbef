"""The adaptive regressor Phi of MRAC/MPC (Eq 4.12, 4.14, 4.15).

Each controlled link i has its own list of regressor elements Phi_i,j, the
dynamic terms whose weight theta_i,j the adaptive law adjusts (Eq 4.11) and
whose weighted sum is Omega_i (Eq 4.12). The elements are written as the
thesis writes them, numbered from 1, in the state order of Eq 3.6 / 3.14
(x = [qd, q, p+, p-]):

- ``a[m,n]``: entry (m, n) of the continuous A of Eq 3.16 (or Eq 3.8) at the
  current state, times the state x_n, i.e. the term a_m,n x_n of row m of
  xdot = A x (``a[2,6]`` is King Louie's a_2,6 q_2, the stiffness
  acceleration of link 2);
- ``g[i]``: element i of M^-1(q) G(q), the gravity acceleration of link i
  (Eq 3.13);
- ``M[i,j]``: entry (i, j) of the mass matrix (the Grub's "I" of Eq 4.14 is
  ``M[1,1]``);
- ``1``: a constant (a bias; not in the thesis, offered for other laws).

:data:`GRUB_PHI` is Eq 4.14, :data:`KING_LOUIE_PHI` Eq 4.15 (one tuple per
link, the columns of the thesis's matrix without its zero padding).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from numba import njit

from plant.model import ArmModel

__all__ = ["RegressorError", "Regressor", "GRUB_PHI", "KING_LOUIE_PHI", "default_layout", "prediction_layout"]

# Eq 4.14: [a11 qd, a12 q, a13 p+, a14 p-, I^-1 G, I]
GRUB_PHI: tuple[tuple[str, ...], ...] = (("a[1,1]", "a[1,2]", "a[1,3]", "a[1,4]", "g[1]", "M[1,1]"),)

# Eq 4.15, columns 1-4 (links 1-4); columns 3 and 4 are identical in the thesis.
_KL_DISTAL = ("a[1,5]", "a[1,9]", "a[3,7]", "a[3,11]", "a[3,15]", "a[4,8]", "a[4,12]", "a[4,16]", "g[2]", "g[3]")
KING_LOUIE_PHI: tuple[tuple[str, ...], ...] = (
    ("a[1,5]", "a[1,9]", "a[1,13]", "a[4,8]", "g[2]", "g[3]"),
    ("a[2,6]", "g[2]"),
    _KL_DISTAL,
    _KL_DISTAL,
)

_TERM = re.compile(r"^\s*(?:(a|M)\[\s*(\d+)\s*,\s*(\d+)\s*\]|(g)\[\s*(\d+)\s*\]|(1))\s*$")


class RegressorError(ValueError):
    """A regressor element that does not parse or does not fit the model."""


@dataclass(frozen=True)
class _Term:
    kind: str  # "a", "M", "g" or "1"
    row: int  # 0-based
    col: int  # 0-based (the state for "a", the column for "M"; unused otherwise)


def _parse(text: str, n_joints: int, n_states: int) -> _Term:
    match = _TERM.match(text)
    if not match:
        raise RegressorError(f"regressor element {text!r}: write a[m,n], g[i], M[i,j] or 1 (numbered from 1)")
    kind, r, c, gf, gi, one = match.groups()
    if one:
        return _Term("1", 0, 0)
    if gi:
        i = int(gi)
        if not 1 <= i <= n_joints:
            raise RegressorError(f"regressor element {text!r}: links are 1..{n_joints}")
        return _Term(gf, i - 1, 0)
    m, n = int(r), int(c)
    limit_r, limit_c = (n_states, n_states) if kind == "a" else (n_joints, n_joints)
    if not (1 <= m <= limit_r and 1 <= n <= limit_c):
        what = "A" if kind == "a" else "M"
        raise RegressorError(f"regressor element {text!r}: {what} is {limit_r} x {limit_c} for this model")
    return _Term(kind, m - 1, n - 1)


def default_layout(model: ArmModel, joints: Sequence[int]) -> tuple[tuple[str, ...], ...]:
    """The regressor of the thesis for ``model``'s controlled ``joints``
    (Eq 4.14 for the Grub, Eq 4.15 for King Louie's four links); for other
    arms (Baxter: the thesis adapts none), each link's own damping,
    stiffness and gravity accelerations (assumed)."""
    n = model.n_joints
    if model.name == "grub" and n == 1:
        table = GRUB_PHI
    elif model.name == "king-louie" and n == 4:
        table = KING_LOUIE_PHI
    else:
        table = tuple((f"a[{i + 1},{i + 1}]", f"a[{i + 1},{n + i + 1}]", f"g[{i + 1}]") for i in range(n))
    return tuple(table[j] for j in joints)


def prediction_layout(model: ArmModel, joints: Sequence[int]) -> tuple[tuple[str, ...], ...]:
    """The composite law's regressor (ours): per controlled link, its own
    acceleration terms, its row of A times each of its own states (qd_i, q_i
    and, pneumatic, p+_i, p-_i), and its gravity acceleration g[i]. A payload
    the model misses scales these (M grows) and adds gravity torque."""
    n = model.n_joints
    per_joint = model.n_states // n
    return tuple(
        tuple(f"a[{j + 1},{k * n + j + 1}]" for k in range(per_joint)) + (f"g[{j + 1}]",) for j in joints
    )


class Regressor:
    """Phi of each controlled link, evaluated at the current state (Eq 4.12).

    Args:
        model: the nominal model (sizes and, for ``g`` and ``M``, its dynamics).
        layout: one tuple of element strings per controlled link.
    The elements of all links form one flat vector (link by link), the layout
    of theta, Gamma and sigma; :attr:`segments` gives each link's slice.
    """

    def __init__(self, model: ArmModel, layout: Sequence[Sequence[str]]) -> None:
        self.layout: tuple[tuple[str, ...], ...] = tuple(tuple(str(t).strip() for t in link) for link in layout)
        if not self.layout or any(len(link) == 0 for link in self.layout):
            raise RegressorError("every controlled link needs at least one regressor element")
        terms = [_parse(t, model.n_joints, model.n_states) for link in self.layout for t in link]
        sizes = [len(link) for link in self.layout]
        bounds = np.concatenate([[0], np.cumsum(sizes)])
        self.segments: tuple[slice, ...] = tuple(slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]))
        self.size = len(terms)
        self._link_of = np.repeat(np.arange(len(sizes)), sizes)
        kinds = np.array([t.kind for t in terms])
        rows = np.array([t.row for t in terms], dtype=int)
        cols = np.array([t.col for t in terms], dtype=int)
        self._a = np.flatnonzero(kinds == "a"), rows[kinds == "a"], cols[kinds == "a"]
        self._m = np.flatnonzero(kinds == "M"), rows[kinds == "M"], cols[kinds == "M"]
        self._g = np.flatnonzero(kinds == "g"), rows[kinds == "g"]
        self._one = np.flatnonzero(kinds == "1")
        self._needs_dynamics = bool(self._m[0].size or self._g[0].size)
        self._compiled = (*self._a, *self._g, self._one)  # what _state_terms reads
        self._derivative_index: dict[tuple[int, ...], tuple[np.ndarray, ...]] = {}

    @property
    def n_links(self) -> int:
        return len(self.layout)

    def evaluate(
        self,
        model: ArmModel,
        x: np.ndarray,
        a_matrix: np.ndarray,
        gravity_accel: np.ndarray | None = None,
    ) -> np.ndarray:
        """Phi, flat (size,), at state ``x`` with ``a_matrix`` the continuous A
        (Eq 3.8 / 3.16) at that state; ``gravity_accel`` is M^-1 G at x when
        the caller has it (it saves two rigid-body calls)."""
        phi = np.empty(self.size)
        if gravity_accel is not None and not self._m[0].size:  # the control loop's case: one compiled call
            _state_terms(np.ascontiguousarray(a_matrix, dtype=float), np.ascontiguousarray(x, dtype=float),
                         np.ascontiguousarray(gravity_accel, dtype=float), *self._compiled, phi)
            return phi
        idx, rows, cols = self._a
        phi[idx] = a_matrix[rows, cols] * x[cols]
        phi[self._one] = 1.0
        if self._needs_dynamics:
            q = x[model.n_joints : 2 * model.n_joints]
            if self._g[0].size:
                g = gravity_accel if gravity_accel is not None else model.body.mass_matrix_inverse(q) @ model.gravity(q)
                phi[self._g[0]] = g[self._g[1]]
            if self._m[0].size:
                mass = model.mass_matrix(q)
                phi[self._m[0]] = mass[self._m[1], self._m[2]]
        return phi

    def state_derivative(self, a_matrix: np.ndarray, states: np.ndarray) -> np.ndarray:
        """d Phi / d x_s for the given states (size, len(states)) where A does not
        depend on them (the pressures): the a-terms' a_m,n where n is one of
        them, zero for every other element."""
        key = tuple(int(s) for s in states)
        if key not in self._derivative_index:  # which a-terms multiply which of these states, once
            idx, rows, cols = self._a
            position = {s: k for k, s in enumerate(key)}
            hit = np.array([c in position for c in cols], dtype=bool)
            self._derivative_index[key] = (idx[hit], rows[hit], cols[hit], np.array([position[c] for c in cols[hit]], int))
        elements, rows, cols, which = self._derivative_index[key]
        out = np.zeros((self.size, len(key)))
        out[elements, which] = a_matrix[rows, cols]
        return out

    def typical_magnitudes(self, model: ArmModel, samples: int = 256, seed: int = 0) -> np.ndarray:
        """The RMS of each element over states drawn uniformly from the working
        range (q within +-45 deg, qd within +-1 rad/s, pressures within their
        limits; a fixed seed, so deterministic): the scale s_j that makes the
        adaptive gains comparable across elements of very different sizes (a
        pressure term of the wrist is ~3000 rad/s^2, a gravity term ~10)."""
        rng = np.random.default_rng(seed)
        n = model.n_joints
        sq = np.zeros(self.size)
        for _ in range(samples):
            x = np.zeros(model.n_states)
            x[:n] = rng.uniform(-1.0, 1.0, n)
            x[n : 2 * n] = rng.uniform(-np.pi / 4, np.pi / 4, n)
            if model.n_states > 2 * n:
                x[2 * n :] = rng.uniform(model.u_min.min(), model.u_max.max(), model.n_states - 2 * n)
            a_matrix = model.state_matrices(x)[0]
            sq += self.evaluate(model, x, a_matrix) ** 2
        rms = np.sqrt(sq / samples)
        return np.where(rms > 1e-9, rms, 1.0)

    def per_link_sum(self, values: np.ndarray) -> np.ndarray:
        """Sum a flat (size,) vector link by link: Omega_i = sum_j theta_i,j Phi_i,j (Eq 4.12)."""
        return np.bincount(self._link_of, weights=values, minlength=self.n_links)

    def link_of_element(self) -> np.ndarray:
        """For each flat element, the index of its link (in the controlled links)."""
        return self._link_of.copy()


@njit(cache=True)
def _state_terms(
    a_matrix: np.ndarray, x: np.ndarray, gravity_accel: np.ndarray, a_idx: np.ndarray, a_rows: np.ndarray,
    a_cols: np.ndarray, g_idx: np.ndarray, g_rows: np.ndarray, one_idx: np.ndarray, out: np.ndarray,
) -> None:
    """Phi's ``a[m,n]`` terms a_mn x_n, ``g[i]`` terms and constants into ``out``
    (what :meth:`Regressor.evaluate` does with numpy, in one call)."""
    for k in range(a_idx.shape[0]):
        out[a_idx[k]] = a_matrix[a_rows[k], a_cols[k]] * x[a_cols[k]]
    for k in range(g_idx.shape[0]):
        out[g_idx[k]] = gravity_accel[g_rows[k]]
    for k in range(one_idx.shape[0]):
        out[one_idx[k]] = 1.0
