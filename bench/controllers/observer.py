"""Extended-state observers of the Brunovsky chains: the lumped disturbance, estimated.

Under the model's linearizing law ``u = alpha(x) + beta(x) v`` the truth's output obeys
``y_i^(r_i) = v_i + sigma_i``: ``sigma_i`` lumps all that the model's law leaves
uncancelled (a wrong mass, stiffness or inertia, a load). With the model exact it is
zero. An extended-state observer (ESO) estimates ``y_i, y_i', ..., y_i^(r_i - 1)`` and
``sigma_i`` from the measured output ``y_i`` alone, with ``sigma_i`` modelled as a
polynomial in time of degree ``m - 1``: ``sigma_i^(m) = 0`` (``m = 1``, a constant, is
the observer of active disturbance rejection control; ``m > 1`` is a generalized ESO).
MPC-FL then acts on the estimated chain and applies ``v - sigma_bar``, so that the chain
the truth follows is again ``y^(r) = v`` up to the estimation error
(:mod:`bench.controllers.mpc_fl`).

**Discrete, at the control interval.** The chain of ``r + m`` integrators is discretized
exactly over one interval with the applied ``v`` held, as the sampled loop holds it (the
FL law evaluated at every integration stage, ``fl_hold = "v"``), and is corrected by the
measured output as a current estimator: ``s_pred = Phi s + Gam v_applied``, then
``s = s_pred + L (y - s_pred[0])``. The error dynamics are ``e+ = (I - L c) Phi e``
(``c`` picks ``y``), their poles placed at ``exp(-omega dt (1 + 0.05 k))``, ``k = 0 ..
r + m - 1`` (distinct, about ``omega``: the observer's bandwidth). The gain is placed on
the states scaled by ``dt^k``, where ``Phi`` holds ``1/k!``; placed on the raw states,
whose ``Phi`` holds ``dt^k / k!`` (1 down to 1e-15 for seven states at ``dt = 0.01``), the
poles came out 0.3-0.8 off. Where the model is exact the prediction is exact, the
innovation zero and ``sigma_hat`` zero: MPC-FL with an observer is then plain MPC-FL to
rounding.

**The cancellation is held as v is.** ``sigma`` changes within an interval (on the joint
under a 20 % mass error ``sigma`` reaches 120 and changes by up to 0.15 an interval), while
the applied ``v`` is held; ``sigma_bar`` is therefore ``sigma``'s mean over the coming
interval from its estimated derivatives, ``sum_k sigma^(k) dt^k / (k + 1)!``, not its
value at the sample (which left a bias of half a change an interval, enough to swing
the paper's slow MPC off by radians).

**Why the order matters** (docs/controllers.md "An observer for model mismatch"): the
estimation error of an ESO of order ``m`` behaves as ``sigma^(m) / omega^m`` times a
constant; with ``sigma`` proportional to the state it acts on the chain as an extra
feedback at the ``m``-th derivative, and the paper's tuning (``p = 0.5``: poles near
-0.5) leaves little gain there to absorb it. ``m = 1`` and ``2`` are not enough on the
joint; ``m = 3`` is (the default).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

OBSERVERS = ("none", "eso")
#: Highest disturbance order accepted (a chain of r + m integrators).
MAX_ORDER = 6
#: How far the placed poles may be from those asked for (relative), and from the unit
#: circle, before the gain is refused.
POLE_TOL = 1e-3


_RANGE = ("the range that places scales as 1/dt: about 2 to 200 rad/s at dt = 0.01 s with "
          "the default order")


def check_observer(params) -> None:
    """Check ``observer``, ``observer_bandwidth`` and ``observer_order``.

    Raises ``ValueError(key, expected, got)``.
    """
    if params.observer not in OBSERVERS:
        raise ValueError("observer", " or ".join(repr(o) for o in OBSERVERS), params.observer)
    w = params.observer_bandwidth
    if isinstance(w, bool) or not isinstance(w, (int, float)) or not (w > 0 and
                                                                     math.isfinite(w)):
        raise ValueError("observer_bandwidth", "a positive bandwidth [rad/s]", w)
    m = params.observer_order
    if isinstance(m, bool) or not isinstance(m, int) or not 1 <= m <= MAX_ORDER:
        raise ValueError("observer_order", f"a disturbance order from 1 (a constant) to "
                         f"{MAX_ORDER}", m)
    if params.observer != "none" and getattr(params, "constraint_points", 1) != 1:
        raise ValueError("observer", "'none' with constraint_points > 1 (the bounds along the "
                         "horizon are not shifted by the estimated disturbance)",
                         params.observer)


@dataclass
class ChainObserver:
    """The ESO of one chain: ``y^(r) = v + sigma``, ``sigma^(m) = 0`` (see the module).

    Parameters
    ----------
    r : the chain's length (the output's relative degree)
    m : the disturbance's order
    omega : the bandwidth [rad/s]
    dt : the control interval [s]
    """

    r: int
    m: int
    omega: float
    dt: float

    def __post_init__(self):
        from scipy.signal import place_poles

        n = self.r + self.m
        A = np.diag(np.ones(n - 1), 1)  # y, y', ..., y^(r-1), sigma, ..., sigma^(m-1)
        B = np.zeros((n, 1))
        B[self.r - 1, 0] = 1.0
        M = np.zeros((n + 1, n + 1))
        M[:n, :n], M[:n, n:] = A, B
        E = sla.expm(M * self.dt)
        self.Phi, self.Gam = E[:n, :n].copy(), E[:n, n].copy()
        T = self.dt ** np.arange(n)  # the states scaled by dt^k (see the module)
        Phi_s = self.Phi * T[:, None] / T[None, :]
        c = np.eye(n)[:1]
        self.poles = np.exp(-self.omega * self.dt * (1.0 + 0.05 * np.arange(n)))
        try:
            L_s = place_poles(Phi_s.T, (c @ Phi_s).T, self.poles).gain_matrix.T[:, 0]
        except (ValueError, np.linalg.LinAlgError):
            raise ValueError("observer_bandwidth", f"a bandwidth whose observer poles can be "
                             f"placed with observer_order = {self.m} (at dt = {self.dt:g} s "
                             f"the poles asked for, "
                             f"exp(-omega dt (1 + 0.05 k)), are too close to 0 or to each "
                             f"other); {_RANGE}", self.omega) from None
        self.L = L_s / T
        # the sigma_bar of the coming interval from [sigma, sigma', ...]: its mean
        self.mean = np.array([self.dt ** k / math.factorial(k + 1) for k in range(self.m)])
        self.state = np.zeros(n)
        self.started = False  # the first update starts it at rest at y (see update)
        self._check()

    def error_poles(self) -> np.ndarray:
        """Return the eigenvalues of the estimation error's dynamics ``(I - L c) Phi``."""
        n = self.r + self.m
        return np.linalg.eigvals((np.eye(n) - np.outer(self.L, np.eye(n)[0])) @ self.Phi)

    def _check(self) -> None:
        """Refuse a gain whose error dynamics are not the stable ones asked for."""
        got = np.sort_complex(self.error_poles())
        worst = float(np.max(np.abs(got)))
        off = float(np.max(np.abs(np.sort(got.real) - np.sort(self.poles))))
        if not (worst < 1.0 - 1e-12 and off <= POLE_TOL * max(1.0, float(self.poles.max()))):
            raise ValueError("observer_bandwidth", f"a bandwidth whose observer error dynamics "
                             f"come out as placed with observer_order = {self.m} at dt = "
                             f"{self.dt:g} s (asked at exp(-omega dt (1 + 0.05 k)), "
                             f"placed up to {off:.2g} off them, the largest |pole| "
                             f"{worst:.6g}); {_RANGE}", self.omega)

    def update(self, y: float, v_applied: float) -> np.ndarray:
        """Predict over the last interval (``v_applied`` held), correct by ``y``; return it.

        At the first sample there is no last interval: the state starts at rest at the
        measured output, ``[y, 0, ..., 0]`` and ``sigma = 0``, as MPC-FL assumes the plant
        starts (``v(t_0 - dt) = 0``). Started at zero, a plant at rest away from 0 (the
        maglev at 0.03 m) saw a transient that diverged; started at the chain the model
        computes from the measured state, sensor noise reached its derivatives multiplied
        by ``K/I = 100`` on the joint, and the first seconds swung.
        """
        if not self.started:
            self.started = True
            self.state[:] = 0.0
            self.state[0] = y
            return self.state
        pred = self.Phi @ self.state + self.Gam * v_applied
        self.state = pred + self.L * (y - pred[0])
        return self.state

    def sigma_bar(self) -> float:
        """Return the estimated disturbance's mean over the coming interval."""
        return float(self.mean @ self.state[self.r:])


def observers(params, relative_degrees, dt: float) -> list[ChainObserver] | None:
    """Return one observer per output chain, or ``None`` without one (``observer = "none"``)."""
    if params.observer == "none":
        return None
    return [ChainObserver(int(r), int(params.observer_order), float(params.observer_bandwidth),
                          float(dt)) for r in relative_degrees]


def kernel_data(obs: list[ChainObserver] | None, n_out: int, v_app=None) -> tuple:
    """Return the observers as arrays for a compiled step (:mod:`bench.kernels.observer`).

    ``(sizes, Phi, Gam, L, mean, state, sig, v_app, pred)``: ``sizes[i] = [r_i, m,
    started]`` (a row of zeros without observers), the matrices padded to the longest
    chain, ``sig`` each chain's ``sigma_bar``, ``v_app`` the ``v`` applied over the last
    interval and ``pred`` scratch.
    """
    if obs is None:
        z = np.zeros
        return (np.zeros((n_out, 3), dtype=np.int64), z((n_out, 0, 0)), z((n_out, 0)),
                z((n_out, 0)), z((n_out, 0)), z((n_out, 0)), z(n_out), z(n_out), z(0))
    n = max(o.r + o.m for o in obs)
    m = max(o.m for o in obs)
    sizes = np.array([[o.r, o.m, int(o.started)] for o in obs], dtype=np.int64)
    Phi, Gam, L = np.zeros((n_out, n, n)), np.zeros((n_out, n)), np.zeros((n_out, n))
    mean, state = np.zeros((n_out, m)), np.zeros((n_out, n))
    for i, o in enumerate(obs):
        k = o.r + o.m
        Phi[i, :k, :k], Gam[i, :k], L[i, :k] = o.Phi, o.Gam, o.L
        mean[i, :o.m], state[i, :k] = o.mean, o.state
    applied = np.zeros(n_out) if v_app is None else np.array(v_app, float)
    return sizes, Phi, Gam, L, mean, state, np.zeros(n_out), applied, np.zeros(n)


def prepare(ctrl, plant, n_in: int) -> None:
    """Set a controller up with its observers (its ``reset``): ``ctrl._obs`` and the rest.

    ``ctrl.params`` has ``observer``, ``observer_bandwidth`` and ``observer_order``.
    """
    ctrl._obs = observers(ctrl.params, plant.relative_degrees, ctrl.dt)
    ctrl._chain_start = np.cumsum([0, *plant.relative_degrees[:-1]]).astype(int)
    ctrl._v_app = np.zeros(n_in)  # the v applied over the last interval


def observe(ctrl, x) -> tuple[np.ndarray, np.ndarray]:
    """Update ``ctrl``'s observers from the measured output; return ``z_hat``, ``sigma_bar``.

    Each chain's output is its first Brunovsky state, ``fl_state(x)``'s there (the
    measured output, which the model does not change).
    """
    z = np.asarray(ctrl.plant.fl_state(x), float)
    z_hat, sig = np.empty_like(z), np.empty(len(ctrl._obs))
    for i, (ob, a) in enumerate(zip(ctrl._obs, ctrl._chain_start)):
        z_hat[a:a + ob.r] = ob.update(float(z[a]), float(ctrl._v_app[i]))[:ob.r]
        sig[i] = ob.sigma_bar()
    return z_hat, sig
