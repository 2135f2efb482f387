"""Objects for ActivePose Gym: the procedural part library and user CAD.

Public API::

    Part, Symmetry, mesh_content_hash            # .part
    library_names(), make_part(name)             # .library
    make_socket(clearance), SOCKET_DEPTH, peg_pose_in_socket(insertion)
    load_cad(path, units, name), resolve_object(obj, units), CADError, CADWarning
    convex_decomposition(mesh, max_pieces), cache_dir()
    StablePoses.of(mesh)                         # .stable_poses: resting orientations

All lengths are metres; a part's frame origin is the centre of its
(twin's) axis-aligned bounding box.
"""

from .cad import CADError, CADWarning, load_cad, resolve_object
from .collision import cache_dir, convex_decomposition
from .library import (
    BOLT_PLATE,
    FLANGE,
    KEYED_SHAFT,
    PEG,
    SOCKET,
    SOCKET_DEPTH,
    library_names,
    make_part,
    make_socket,
    peg_pose_in_socket,
)
from .part import Part, Symmetry, mesh_content_hash
from .stable_poses import StablePoses

__all__ = [
    "BOLT_PLATE",
    "CADError",
    "CADWarning",
    "FLANGE",
    "KEYED_SHAFT",
    "PEG",
    "Part",
    "SOCKET",
    "SOCKET_DEPTH",
    "StablePoses",
    "Symmetry",
    "cache_dir",
    "convex_decomposition",
    "library_names",
    "load_cad",
    "make_part",
    "make_socket",
    "mesh_content_hash",
    "peg_pose_in_socket",
    "resolve_object",
]
