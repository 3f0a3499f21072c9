"""What the world does to a run besides the plant: measurement noise, input delay, disturbance.

A ``[robustness]`` table (:mod:`bench.sampling`) may set, besides the drawn parameters::

    noise = { q1 = 1e-3, q1_dot = 1e-2 }          # std of white noise per state, by name
    delay = 1                                     # whole samples
    disturbance = { input = [0.5], from = 10.0 }  # a constant torque per input from `from` on

**Noise.** At sample ``k`` the controller sees ``x_k + n_k``, ``n_k ~ N(0, diag(std^2))``
independently per sample and per state (a state left out has none); the truth, the
applied input's hold law and the records are not changed. The noise of draw ``d`` comes
from ``numpy.random.default_rng([seed, d, 1])`` (the draw's parameters keep the stream
``[seed, d]``), as one ``(samples, n_x)`` array of standard normals drawn before the run
and scaled per state: the same ``(seed, d)`` gives the same noise in any process. A noise
whose every std is 0 is none: the run is the noise-free run, bit for bit.

**Delay.** What the controller commands at sample ``k`` (its ``u``, or its ``v`` when the
loop holds ``v``) reaches the plant at sample ``k + delay``: a first-in first-out queue of
commands. Before the first command arrives, the plant gets the input of rest, all zeros:
``u = 0``, or ``v = 0`` when ``v`` is held (the model's linearizing law with no new input,
``u = alpha(x)``, which holds the plant where it is). A held ``v`` is realised, as without
a delay, by ``u = alpha(x) + beta(x) v`` with the model, on the true state, at every stage.
The records keep the command at its own sample (``u_cmd``, ``v``) and the input applied at
the sample it was applied (``u``).

**Disturbance.** A constant torque per input, added to the input the plant gets from the
time ``from`` on (default 0: throughout), at every stage of the integration whose time is
at or after it; it is added after the clip to the bounds: a disturbance is the world's,
not the actuator's. The records (``u``, ``u_lo``, ``u_hi``) keep the actuator's output;
the plant got that plus the disturbance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: The third entry of a draw's noise stream ``[seed, d, NOISE_STREAM]``.
NOISE_STREAM = 1


@dataclass(frozen=True)
class Perturbation:
    """What a run's world adds to the loop.

    ``noise`` (std per state, or empty), ``delay`` (samples), ``disturbance`` (per input,
    or empty) from time ``start``; ``seed`` and ``draw`` pick the noise's stream.
    """

    noise: tuple = ()
    delay: int = 0
    disturbance: tuple = ()
    start: float = 0.0
    seed: int = 0
    draw: int = 0

    @property
    def noisy(self) -> bool:
        """Whether some state has noise of a positive std."""
        return any(s > 0 for s in self.noise)

    @property
    def disturbed(self) -> bool:
        """Whether a disturbance is set (even of zeros: it is added all the same)."""
        return bool(self.disturbance)

    def noise_samples(self, n: int, n_x: int) -> np.ndarray:
        """Return the ``(n, n_x)`` noise the controller sees, ``(0, n_x)`` without noise."""
        if not self.noisy:
            return np.zeros((0, n_x))
        rng = np.random.default_rng([self.seed, self.draw, NOISE_STREAM])
        return rng.standard_normal((n, n_x)) * np.asarray(self.noise, float)

    def loop_array(self, n_u: int) -> np.ndarray:
        """Return ``[delay, start, on, d_0 .. d_{n_u - 1}]`` for the compiled loop."""
        d = self.disturbance if self.disturbed else (0.0,) * n_u
        return np.array([float(self.delay), self.start, float(self.disturbed), *d], float)


#: No perturbation: the run as it ever was.
NONE = Perturbation()


def of(resolved: dict | None, state_names, seed: int = 0, draw: int = 0) -> Perturbation:
    """Return the perturbation of a config's resolved ``perturb`` table (see the module).

    ``resolved``: ``{"noise": {name: std}, "delay": d, "disturbance": {"input": [...],
    "from": t}}``, each key optional; ``None`` or empty: :data:`NONE`.
    """
    if not resolved:
        return NONE
    noise = resolved.get("noise") or {}
    std = tuple(float(noise.get(name, 0.0)) for name in state_names) if noise else ()
    dist = resolved.get("disturbance") or {}
    return Perturbation(std, int(resolved.get("delay", 0)),
                        tuple(map(float, dist.get("input", ()))), float(dist.get("from", 0.0)),
                        seed, draw)


def on(p: Perturbation, t: float) -> bool:
    """Whether the disturbance acts at time ``t``."""
    return p.disturbed and t >= p.start


def finite(v) -> bool:
    """Whether ``v`` is a real number (not a bool) and finite."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
