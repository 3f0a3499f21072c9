"""The physical consistency audit of ``bench compare`` (``audit.md``).

For the joint, :func:`audit_table`: the input each case needs at rest against the paper's
input ranges and levels. For the arm, :func:`energy_audit`: the kinetic energy with the
printed and the textbook Coriolis vector, and :func:`momentum_audit`: the paper's Case C
torques on joint 1 against the momentum of a move from rest to rest. The notes of
``audit.md`` are here too; :mod:`bench.studies.compare` writes the file.
"""

from __future__ import annotations

import math

import pandas as pd

from bench import paper
from bench.config import ExperimentConfig
from bench.studies.tables import CONTROLLERS, _ours


def audit_table(cfgs: dict[str, ExperimentConfig], published: pd.DataFrame | None = None
                ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Set the input each case needs at rest against the paper's input ranges and levels.

    For every case and level: the input that holds the reference at rest, whether the
    level allows it, the highest output any controller could hold within the level,
    and the largest input the paper reports (Table 3) set against the rest input.
    """
    pub = paper.load() if published is None else published
    t3 = pub[(pub.table == 3)]
    paper_umax = {r.controller: float(r.value) for r in t3.itertuples() if r.metric == "u_max"}
    rows = []
    for name, cfg in cfgs.items():
        plant = cfg.make_plant()
        _, u_e = plant.equilibrium(cfg.reference)
        u_rest = float(u_e[0])
        for b in cfg.levels:
            a = b.u_max[0]
            if math.isfinite(a):
                # the link hangs at asin(a / (M g L)) at most: u = M g L sin(q1) at rest
                mgl = u_rest / math.sin(cfg.reference[0])
                hold = math.asin(min(1.0, a / mgl))
                can = a >= u_rest
            else:
                hold, can = cfg.reference[0], True
            rows.append({"config": name, "g": plant.params.g, "level": b.label,
                         "rest input for 0.6 rad [N m]": u_rest,
                         "level can hold 0.6 rad": "yes" if can else "no",
                         "highest angle held at rest [rad]": hold})
    df = pd.DataFrame(rows)
    paper_rows = pd.DataFrame([{"controller": c, "paper's largest input (Table 3) [N m]": v}
                               for c, v in paper_umax.items()])
    return df, paper_rows


# --- the arm's audit ----------------------------------------------------------------------
def momentum_audit(stated_c: pd.DataFrame, published: pd.DataFrame | None = None
                   ) -> pd.DataFrame:
    """Check the paper's Case C torques on joint 1 against the momentum of a rest-to-rest move.

    Without gravity ``theta1`` is a cyclic coordinate: with the Coriolis vector of this mass
    matrix, ``d/dt (M11 th1' + M12 th2') = u1`` exactly, so a move from rest to rest needs
    ``int u1 dt = 0``: ``u1`` must change sign (or stay zero). A published range of ``u1``
    that stays on one side of zero with a nonzero peak cannot come from such a move. (With
    the printed vector the momentum changes by ``int h (th1'^2 - th2'^2) dt`` besides, a
    small term at the rates of a slow move.)
    """
    pub = paper.load() if published is None else published
    t6 = pub[(pub.table == 6) & (pub.output == "theta1")]
    rows = []
    for c in CONTROLLERS:
        lo = float(t6[(t6.controller == c) & (t6.metric == "u_min")].value.iloc[0])
        hi = float(t6[(t6.controller == c) & (t6.metric == "u_max")].value.iloc[0])
        ours_lo = _ours(stated_c, c, "none", "theta1", "u_min")
        ours_hi = _ours(stated_c, c, "none", "theta1", "u_max")
        one_sided = (lo >= 0 and hi > 0) or (hi <= 0 and lo < 0)
        rows.append({"controller": c, "paper u1 range [N m]": f"({lo:.4f}, {hi:.4f})",
                     "ours [N m]": f"({ours_lo:.4f}, {ours_hi:.4f})",
                     "paper's range possible from rest to rest": "no" if one_sided else "yes"})
    return pd.DataFrame(rows)


def energy_audit(cfg: ExperimentConfig, seconds: float = 10.0) -> pd.DataFrame:
    """Kinetic energy of the arm coasting with ``u = 0``, printed and textbook Coriolis.

    The textbook vector conserves ``0.5 theta'^T M theta'``; Eq. (48) as printed does not.
    """
    import dataclasses as dc

    from bench.integrate import rk4

    rows = []
    for cor in ("printed", "textbook"):
        plant = type(cfg.make_plant())(dc.replace(cfg.plant_params, coriolis=cor))
        x = [0.0, 0.5, 1.0, -1.0]
        e0 = plant.kinetic_energy(x)
        lo = hi = e0
        for k in range(int(seconds / 0.001)):
            x = rk4(lambda t, xx: plant.dynamics(t, xx, (0.0, 0.0)), k * 0.001, x, 0.001, 1)
            e = plant.kinetic_energy(x)
            lo, hi = min(lo, e), max(hi, e)
        rows.append({"Coriolis vector": cor, "start": "theta = (0, 0.5), rates (1, -1)",
                     "kinetic energy at 0 [J]": e0, "least [J]": lo, "greatest [J]": hi,
                     "swing relative to start": (hi - lo) / e0})
    return pd.DataFrame(rows)


_MOMENTUM_NOTE = ("Without gravity theta1 is cyclic: with the Coriolis vector of this mass "
                  "matrix d/dt (M11 theta1' + M12 theta2') = u1, so a move from rest to rest "
                  "needs the integral of u1 to vanish, and u1 must change sign. A published "
                  "u1 range on one side of zero with a nonzero peak cannot come from one "
                  "(with the printed vector the momentum also changes by the integral of "
                  "h (theta1'^2 - theta2'^2), small at the rates of a slow move).")
_ARM_AUDIT_NOTE = ("The arm has no gravity, so it needs no input at rest and every Case D "
                   "level can hold the references. Eq. (48)'s Coriolis vector as printed is "
                   "not the one of its mass matrix: with u = 0 the kinetic energy "
                   "0.5 theta'^T M theta' must stay constant, and with the printed vector it "
                   "does not (RK4 at 1 ms for 10 s; the textbook vector holds it to "
                   "integrator accuracy).")
_AUDIT_NOTE = ("Holding q1 = 0.6 rad at rest needs u = M g L sin(0.6): the spring carries the "
               "link's weight and the motor holds the spring. With Table 2 (g = 9.81) that is "
               "5.539 N m, more than every Case B level and five times the largest input the "
               "paper reports for MPC-FL in Case A. With g = 1 (M g L = 1) it is 0.565 N m, "
               "which lies between the paper's two smallest levels and below every input "
               "range it reports.")
