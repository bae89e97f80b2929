"""Reference trajectories ``x_ref, v_ref`` (eqs. 20a-20b) and the two references of Section IV-A.

- :mod:`~flatmpc.reference.base`: :class:`Reference` (eq. 20a by construction), :func:`with_drag`,
  :func:`check_reference` (eq. 20b), :func:`check_ts` (the one sampling-time check).
- :mod:`~flatmpc.reference.smoothstep`: the quintic :func:`smoothstep` of Ref. 2's transitions and
  the bridge's take-off and landing.
- Ref. 1 (eq. 27): :func:`waypoints` (:mod:`~flatmpc.reference.waypoints`), a length-minimal
  quadratic B-spline found with Clarabel.
- Ref. 2 (eq. 28): :func:`circle` (:mod:`~flatmpc.reference.circle`), with smooth transitions from
  and to hover.
- A user's trajectory: :func:`load_csv` (:mod:`~flatmpc.reference.csv`). :func:`by_name` picks one
  of the three.

Units: s, m, m/s, m/s^2; ``v_ref`` is the virtual acceleration of eq. 5 (without gravity).
"""

from flatmpc.reference.base import TS_REL_TOL, Reference, check_reference, check_ts, for_model, with_drag
from flatmpc.reference.circle import circle
from flatmpc.reference.csv import load_csv
from flatmpc.reference.named import by_name
from flatmpc.reference.smoothstep import smoothstep, smoothstep_integral
from flatmpc.reference.waypoints import (
    DEFAULT_MARGIN,
    DEFAULT_SMOOTHING,
    WAYPOINT_TIMES_S,
    WAYPOINTS_M,
    waypoints,
)

__all__ = [
    "DEFAULT_MARGIN",
    "DEFAULT_SMOOTHING",
    "TS_REL_TOL",
    "WAYPOINTS_M",
    "WAYPOINT_TIMES_S",
    "Reference",
    "by_name",
    "check_reference",
    "check_ts",
    "circle",
    "for_model",
    "load_csv",
    "smoothstep",
    "smoothstep_integral",
    "waypoints",
    "with_drag",
]
