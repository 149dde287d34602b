"""The maps the simulated vehicle drives through: Tim Bailey's landmark and waypoint files.

A world ``<name>`` is the pair ``data/example_<name>_lm.csv`` and ``data/example_<name>_wp.csv``
shipped inside the package (columns ``x,y`` in metres). Landmark ids are the row indices
``0..N-1``, so the id a camera frame reports is the row of the true map.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from importlib import resources

import numpy as np

_DATA = resources.files(__package__).joinpath("data")
_PREFIX, _LANDMARKS, _WAYPOINTS = "example_", "_lm.csv", "_wp.csv"


@dataclass(frozen=True)
class World:
    name: str
    landmarks: np.ndarray  # (N, 2) m, row i is landmark id i; read-only
    waypoints: np.ndarray  # (M, 2) m, in the order to visit; read-only

    def landmark_dict(self) -> dict[int, np.ndarray]:
        return {i: xy for i, xy in enumerate(self.landmarks)}


def list_worlds() -> list[str]:
    names = []
    for entry in _DATA.iterdir():
        n = entry.name
        if n.startswith(_PREFIX) and n.endswith(_LANDMARKS):
            world = n[len(_PREFIX) : -len(_LANDMARKS)]
            if _DATA.joinpath(_PREFIX + world + _WAYPOINTS).is_file():
                names.append(world)
    return sorted(names)


@functools.lru_cache(maxsize=None)
def load_world(name: str) -> World:
    """Load a world by name; cached, so the arrays are shared and therefore read-only."""
    if name not in list_worlds():
        raise ValueError(f"unknown world {name!r} (available: {', '.join(list_worlds())})")
    return World(
        name,
        _read_xy(_PREFIX + name + _LANDMARKS),
        _read_xy(_PREFIX + name + _WAYPOINTS),
    )


def _read_xy(filename: str) -> np.ndarray:
    with _DATA.joinpath(filename).open("r") as f:
        header = f.readline().strip().replace(" ", "")
        if header != "x,y":
            raise ValueError(f"{filename}: expected header 'x,y', got {header!r}")
        xy = np.loadtxt(f, delimiter=",", ndmin=2, dtype=float)
    if xy.shape[1] != 2 or len(xy) == 0 or not np.all(np.isfinite(xy)):
        raise ValueError(f"{filename}: expected rows of two finite numbers")
    xy.setflags(write=False)
    return xy
