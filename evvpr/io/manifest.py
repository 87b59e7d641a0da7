"""The index of a synthetic world: ``manifest.json``.

:func:`sim.scenes.synth` writes one beside the recordings it simulates; evaluation,
scoring and visualisation read it here, without the simulator. Its JSON holds
``seed``, ``size``, ``spec``, ``route``, ``conditions``, ``sensor``, ``runtime_s``
and ``traverses``: one summary per traverse with its ``name``, ``condition``,
``file`` (the evvpr HDF5 recording), ``edges_file`` (ground-truth edges
``/edges/t_us``, ``/edges/data``), ``sample_t_us``, ``sample_s_m`` and counts; file
names are relative to the manifest's folder.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["Manifest"]


@dataclass(frozen=True)
class Manifest:
    """What :func:`sim.scenes.synth` wrote (the content of ``manifest.json``).

    Attributes
    ----------
    path
        The manifest file.
    data
        The parsed JSON (see the module notes).
    """

    path: Path
    data: dict = field(repr=False)

    @property
    def folder(self) -> Path:
        return self.path.parent

    @property
    def traverses(self) -> list[dict]:
        return self.data["traverses"]

    def traverse(self, name: str) -> dict:
        for t in self.traverses:
            if t["name"] == name:
                return t
        raise KeyError(f"no traverse {name!r} in {self.path}; available: {', '.join(self.names)}")

    @property
    def names(self) -> list[str]:
        return [t["name"] for t in self.traverses]

    def file(self, name: str) -> Path:
        """Events file of traverse ``name``."""
        return self.folder / self.traverse(name)["file"]

    def edges_file(self, name: str) -> Path:
        """Ground-truth edges file of traverse ``name``."""
        return self.folder / self.traverse(name)["edges_file"]

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Manifest:
        """Read ``manifest.json`` (or the folder holding it)."""
        path = Path(path)
        if path.is_dir():
            path = path / "manifest.json"
        return cls(path, json.loads(path.read_text()))
