"""The work-directory layout: where every stage writes its outputs.

One work directory per site (``paths.work`` in the config)::

    <work>/
      catalog.sqlite            the site's catalog (captures, stage status, pairs, runs, field)
      locks/pipeline.lock       flock held by run / ingest / watch (one writer at a time)
      logs/run-<id>.log         one log file per run
      hdr/<camera>/<key>.exr    HDR radiance of each capture (pipeline.artefacts.HdrFrame)
      unwrap/<key>.exr          sky lat-long map (pipeline.artefacts.SkyMap)
      fill/<key>.exr            filled sky lat-long map (pipeline.artefacts.SkyMap)
      field/field-<id>.relume/  the reflectance field store (pipeline.fieldstore), tile by tile
      render/<sequence>/        float EXR frames of each rendered sequence and frames.json
                                (pipeline.artefacts.RenderedSequence)
      export/                   MP4s, contact sheets, report (HTML + JSON)

Channel layouts and the field store's format: docs/FORMATS.md. ``<key>`` is a
capture's catalog key, ``<camera>-<first 16 hex digits of its content hash>``: stable
across reruns and independent of arrival order. Raw captures stay in the inbox and are
never moved, deleted or rewritten. Every file is written atomically (temporary name ``.<name>.tmp<pid>`` in the same folder, then rename); a
run removes the temporaries a killed run left behind before it starts.
"""

from __future__ import annotations

import re
import shutil
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import ConfigError


_OUTPUT_FOLDERS = ("hdr", "unwrap", "fill", "field", "render", "export")
_TEMP_NAME = re.compile(r"^\..+\.tmp\d+")


@dataclass(frozen=True)
class WorkDir:
    """Paths inside one site's work directory (pure path arithmetic, no I/O)."""

    root: Path

    @property
    def catalog(self) -> Path:
        return self.root / "catalog.sqlite"

    @property
    def lock(self) -> Path:
        return self.root / "locks" / "pipeline.lock"

    def log(self, run_id: int) -> Path:
        return self.root / "logs" / f"run-{run_id:05d}.log"

    def hdr(self, camera: str, key: str) -> Path:
        return self.root / "hdr" / camera / f"{key}.exr"

    def unwrap(self, key: str) -> Path:
        return self.root / "unwrap" / f"{key}.exr"

    def fill(self, key: str) -> Path:
        return self.root / "fill" / f"{key}.exr"

    @property
    def field_dir(self) -> Path:
        return self.root / "field"

    def render(self, sequence: str) -> Path:
        return self.root / "render" / sequence

    @property
    def export(self) -> Path:
        return self.root / "export"

    def remove_stale_temporaries(self) -> int:
        """Delete temporary files and folders a killed run left behind; returns how many.

        Every writer in relume uses ``.<name>.tmp<pid>...`` for what it is writing. Call
        this only while holding :attr:`lock`: then no other relume process is writing
        here, and every such name is left over from a killed one.
        """
        removed = 0
        for sub in _OUTPUT_FOLDERS:
            for path in sorted((self.root / sub).rglob(".*.tmp*"), reverse=True):
                if not _TEMP_NAME.match(path.name):
                    continue
                if path.is_dir():
                    shutil.rmtree(path, ignore_errors=True)
                else:
                    path.unlink(missing_ok=True)
                removed += 1
        return removed

    def ensure(self) -> None:
        """Create the top-level folders (idempotent).

        Raises
        ------
        ConfigError
            A folder cannot be made (a file in its place, a read-only or virtual file
            system such as /proc), naming ``paths.work`` and the folder.
        """
        for sub in ("locks", "logs", *_OUTPUT_FOLDERS):
            folder = self.root / sub
            try:
                folder.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise ConfigError(f"paths.work: cannot create the folder {folder} ({exc.strerror}"
                                  f"{': a file is in the way' if folder.exists() else ''}); fix "
                                  "paths.work or what is in the way") from None
