"""The parts the estimation benchmarks run on: the library's four and two CAD files it has never seen."""

from __future__ import annotations

import pathlib

from activepose_envs.cache import cache_dir

DEFAULT_OBJECTS = "flange,keyed_shaft,bolt_plate,peg,unseen,unseen_hex"
UNSEEN_DIR = cache_dir("benchmark_cad")  # $ACTIVEPOSE_CACHE_DIR/benchmark_cad


def resolve_objects(spec: str) -> list[str]:
    """Object names/paths; ``unseen`` / ``unseen_hex`` = CAD files that are not in the library,
    written here: the L-bracket of the estimator benchmark (no symmetry) and the ambiguity
    benchmark's near-symmetric hexagonal bar."""
    out = []
    for o in [s.strip() for s in spec.split(",") if s.strip()]:
        if o in ("unseen", "unseen_hex"):
            from .unseen_parts import write_bracket, write_hex_bar

            path = UNSEEN_DIR / ("l_bracket_mm.stl" if o == "unseen" else "hex_bar_mm.stl")
            if not path.is_file():
                (write_bracket if o == "unseen" else write_hex_bar)(path)
            o = str(path)
        out.append(o)
    return out


def object_label(o: str) -> str:
    return pathlib.Path(o).stem if ("/" in o or o.endswith((".stl", ".obj", ".ply"))) else o


__all__ = ["DEFAULT_OBJECTS", "UNSEEN_DIR", "object_label", "resolve_objects"]
