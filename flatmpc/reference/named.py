"""Pick a reference by name: Ref. 1, Ref. 2 or a user's CSV file."""

from __future__ import annotations

from pathlib import Path

from flatmpc.config import Config
from flatmpc.errors import ReferenceTrajectoryError
from flatmpc.reference.base import Reference
from flatmpc.reference.circle import circle
from flatmpc.reference.csv import load_csv
from flatmpc.reference.waypoints import waypoints


def by_name(name_or_path: str | Path, config: Config) -> Reference:
    """``"waypoints"`` (Ref. 1), ``"circle"`` (Ref. 2) or the path of a CSV file (:func:`load_csv`)."""
    if name_or_path == "waypoints":
        return waypoints(config)
    if name_or_path == "circle":
        return circle(config)
    path = Path(name_or_path)
    if path.suffix.lower() == ".csv" or path.exists():
        return load_csv(path, config)
    raise ReferenceTrajectoryError(
        f"unknown reference {str(name_or_path)!r}: expected 'waypoints', 'circle' or a CSV file"
    )
