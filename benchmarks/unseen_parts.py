"""The two CAD parts outside the library that the benchmarks hold the system to (written as STL, mm).

:func:`write_bracket`: an L-bracket with unequal legs and one hole (no symmetry).
:func:`write_hex_bar`: a hexagonal bar with one pocket (twelve near-symmetries without it).
"""

from __future__ import annotations

import pathlib

import numpy as np
import trimesh

from activepose_envs.geometry import make_pose


def write_bracket(path: pathlib.Path) -> pathlib.Path:
    """An L-bracket with unequal legs and one hole (no symmetry), as an STL in millimetres."""
    base = trimesh.creation.box([60.0, 30.0, 6.0], transform=make_pose(translation=[0.0, 0.0, -12.0]))
    wall = trimesh.creation.box([6.0, 30.0, 30.0], transform=make_pose(translation=[-27.0, 0.0, 0.0]))
    hole = trimesh.creation.cylinder(radius=4.0, height=20.0, sections=32,
                                     transform=make_pose(translation=[12.0, 0.0, -12.0]))
    mesh = trimesh.boolean.difference([trimesh.boolean.union([base, wall], engine="manifold"), hole],
                                      engine="manifold")
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(path)
    return path


def write_hex_bar(path: pathlib.Path) -> pathlib.Path:
    """A near-symmetric unseen part, as an STL in millimetres: a hexagonal bar (36 mm across
    flats, 56 mm long) with ONE 12 x 12 mm pocket, 6 mm deep, in one flat, 10 mm from one end.
    Without the pocket it has the 12 symmetries of a hexagonal prism, so every view that
    does not show the pocket is ambiguous."""
    bar = trimesh.creation.cylinder(radius=36.0 / np.sqrt(3.0), height=56.0, sections=6)  # a vertex at 0 deg
    a = np.radians(30.0)  # a flat's normal
    centre = 18.0 * np.array([np.cos(a), np.sin(a), 0.0]) + np.array([0.0, 0.0, 28.0 - 10.0 - 6.0])
    pocket = trimesh.creation.box([12.0, 12.0, 12.0],
                                  transform=make_pose(trimesh.transformations.rotation_matrix(a, [0, 0, 1])[:3, :3],
                                                      centre))
    mesh = trimesh.boolean.difference([bar, pocket], engine="manifold")
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(path)
    return path


__all__ = ["write_bracket", "write_hex_bar"]
