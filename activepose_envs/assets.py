"""Where the MJCF comes from: Menagerie models (resolved, never vendored) and our own additions.

The Franka Panda is resolved through the ``mujoco-menagerie`` package:

* on a connected machine it is downloaded once and cached (``MENAGERIE_CACHE_DIR``,
  default ``~/.cache/mujoco_menagerie``);
* offline, point ``MENAGERIE_ROOT`` at a folder holding ``franka_emika_panda/``
  (a checkout of google-deepmind/mujoco_menagerie).

``activepose_envs/menagerie_manifest.json`` (installed with the package) names every model used and the git tree id (``oid``)
it was written against; a mismatch with the installed registry is reported as a warning.
"""

from __future__ import annotations

import json
import os
import pathlib
import warnings
from dataclasses import dataclass

MANIFEST_PATH = pathlib.Path(__file__).resolve().parent / "menagerie_manifest.json"


class MenagerieUnavailableError(RuntimeError):
    """The Menagerie model could be neither found locally nor downloaded."""


@dataclass(frozen=True)
class ManifestEntry:
    name: str
    oid: str
    entry_points: tuple[str, ...]


def load_manifest(path: pathlib.Path = MANIFEST_PATH) -> dict[str, ManifestEntry]:
    """The models this project uses, keyed by Menagerie name."""
    data = json.loads(path.read_text())
    return {
        m["name"]: ManifestEntry(m["name"], m["oid"], tuple(m["entry_points"])) for m in data["models"]
    }


def resolve_model_dir(name: str = "franka_emika_panda") -> pathlib.Path:
    """Directory of a Menagerie model, downloading it into the cache on first use.

    Raises :class:`MenagerieUnavailableError` with the exact fix when neither
    ``MENAGERIE_ROOT`` nor the download works.
    """
    import mujoco_menagerie as mm

    manifest = load_manifest()
    robot = mm.get(name)
    expected = manifest.get(name)
    if expected is not None and expected.oid != robot.oid:
        warnings.warn(
            f"{MANIFEST_PATH.name} pins {name} at oid {expected.oid[:12]} but the installed "
            f"mujoco-menagerie registry has {robot.oid[:12]}; the scene may differ from the one tested.",
            stacklevel=2,
        )
    root = os.environ.get("MENAGERIE_ROOT")
    try:
        path = robot.path(progress=None)
    except mm.MenagerieError as e:
        if root:
            how = (
                f"MENAGERIE_ROOT={root} is set but has no '{name}/' folder. Point MENAGERIE_ROOT at a "
                f"directory that contains {name}/ (a mujoco_menagerie checkout), or unset it to download."
            )
        else:
            how = (
                f"it is not in the cache and the download failed ({e}). Either connect to the internet "
                f"once (it is cached afterwards), or clone https://github.com/google-deepmind/mujoco_menagerie "
                f"and run with MENAGERIE_ROOT=/path/to/mujoco_menagerie."
            )
        raise MenagerieUnavailableError(f"Cannot resolve the Menagerie model '{name}': {how}") from e
    return pathlib.Path(path)


def panda_xml(with_hand: bool) -> pathlib.Path:
    """Path of the Menagerie Panda MJCF: ``panda.xml`` (with hand) or ``panda_nohand.xml``."""
    d = resolve_model_dir("franka_emika_panda")
    xml = d / ("panda.xml" if with_hand else "panda_nohand.xml")
    if not xml.is_file():
        raise MenagerieUnavailableError(f"{xml} is missing: the Menagerie folder {d} is incomplete")
    return xml


def main() -> None:
    """``python -m activepose_envs.assets``: resolve every model in the manifest and say where."""
    for name in load_manifest():
        try:
            print(f"{name}: {resolve_model_dir(name)}")
        except MenagerieUnavailableError as e:
            raise SystemExit(f"error: {e}") from None


if __name__ == "__main__":
    main()
