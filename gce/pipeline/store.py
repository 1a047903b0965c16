"""The content-addressed artifact store shared by all recipes and sweeps.

A stage's artifact lives in ``<store>/<stage>/<hash>/`` where the hash covers

- the stage's own config section (canonical JSON of the validated dataclass),
- the hashes of the artifacts the stage consumes, and
- a fingerprint of its data (a manifest's hash, or the file list with sizes and mtimes),

so an artifact is reused by every recipe and sweep point that would compute the same thing,
and changing a pose option never retrains the shape stages. An artifact is written into a
temporary sibling directory and renamed into place only when complete: a directory under its
final name is always whole, and a crashed run leaves only a ``.tmp-*`` directory that is
never read (and is cleaned on the next write of the same artifact). The record
``artifact.json``, whose presence is what :meth:`ArtifactStore.get` checks, is written last,
and the renames run with SIGINT / SIGTERM held (:func:`gce.tasks.interrupt.deferred`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import hashlib
import json
import os
import shutil
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from gce import __version__
from gce.errors import DataError
from gce.tasks.interrupt import deferred

MANIFEST_NAMES = ("manifest.json", "MANIFEST.json")
"""A data root holding one of these is fingerprinted by the manifest's content alone."""

RECORD = "artifact.json"
HASH_LENGTH = 16


def canonical_json(value: Any) -> str:
    """Serialise dataclasses, mappings and sequences deterministically (sorted keys)."""
    return json.dumps(_plain(value), sort_keys=True, separators=(",", ":"))


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if hasattr(value, "node") and callable(value.node):  # a recipe ComponentSpec
        return _plain(value.node())
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


def fingerprint_data(paths: Sequence[str | Path]) -> str:
    """Fingerprint data roots: a manifest's hash, else relative path + size + mtime of files.

    Args:
        paths: Files or directories the stage reads.

    Raises:
        DataError: A path does not exist.
    """
    digest = hashlib.sha256()
    for raw in paths:
        path = Path(raw)
        if not path.exists():
            raise DataError(
                f"data path {path} does not exist. Check the recipe's data root (and run "
                "`gce data check` on it)."
            )
        digest.update(str(path.resolve()).encode())
        manifest = next((path / n for n in MANIFEST_NAMES if (path / n).is_file()), None)
        if manifest is not None:
            digest.update(b"manifest:" + manifest.read_bytes())
            continue
        files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
        for file in files:
            stat = file.stat()
            relative = file.relative_to(path) if file != path else Path(file.name)
            digest.update(f"{relative}\0{stat.st_size}\0{stat.st_mtime_ns}\n".encode())
    return digest.hexdigest()


def artifact_hash(stage: str, config: Any, inputs: Mapping[str, str], data: str) -> str:
    """Return the content hash of a stage's artifact.

    Args:
        stage: Stage name.
        config: The stage's own validated config section.
        inputs: Stage name -> hash of every artifact the stage consumes.
        data: Fingerprint of the stage's data (:func:`fingerprint_data`).
    """
    payload = canonical_json(
        {"stage": stage, "config": config, "inputs": dict(inputs), "data": data}
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:HASH_LENGTH]


@dataclasses.dataclass(frozen=True)
class Artifact:
    """A complete artifact in the store.

    Attributes:
        stage: The stage that wrote it.
        hash: Its content hash.
        path: Its directory.
    """

    stage: str
    hash: str
    path: Path

    def record(self) -> dict[str, Any]:
        """Return the artifact's ``artifact.json`` record."""
        return json.loads((self.path / RECORD).read_text())


class ArtifactStore:
    """Directory-backed store of complete stage artifacts.

    Args:
        root: Store directory (``runs/artifacts`` by default in recipes).
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def path(self, stage: str, digest: str) -> Path:
        """Return where the artifact ``stage/digest`` lives (whether or not it exists)."""
        return self.root / stage / digest

    def get(self, stage: str, digest: str) -> Artifact | None:
        """Return the complete artifact ``stage/digest``, or None."""
        path = self.path(stage, digest)
        return Artifact(stage, digest, path) if (path / RECORD).is_file() else None

    @contextlib.contextmanager
    def write(self, stage: str, digest: str, record: Mapping[str, Any]) -> Iterator[Path]:
        """Yield a temporary directory; on success it becomes the artifact ``stage/digest``.

        An existing artifact of that hash is replaced only once the new one is complete
        (``--force``). On an exception the temporary directory is removed and nothing else
        changes.
        """
        final = self.path(stage, digest)
        final.parent.mkdir(parents=True, exist_ok=True)
        for stale in final.parent.glob(f".tmp-{digest}-*"):
            if not _pid_alive(stale.name.rsplit("-", 1)[-1]):
                shutil.rmtree(stale, ignore_errors=True)
        temporary = final.parent / f".tmp-{digest}-{os.getpid()}"
        shutil.rmtree(temporary, ignore_errors=True)
        temporary.mkdir()
        try:
            yield temporary
            full_record = {
                "stage": stage,
                "hash": digest,
                "gce_version": __version__,
                "created": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
                **record,
            }
            (temporary / RECORD).write_text(json.dumps(_plain(full_record), indent=2))
            with deferred():  # SIGINT / SIGTERM wait until the renames are done
                if final.exists():
                    retired = final.parent / f".old-{digest}-{os.getpid()}"
                    final.rename(retired)
                    temporary.rename(final)
                    shutil.rmtree(retired, ignore_errors=True)
                else:
                    temporary.rename(final)
        except BaseException:
            shutil.rmtree(temporary, ignore_errors=True)
            raise


def _pid_alive(text: str) -> bool:
    try:
        pid = int(text)
    except ValueError:
        return False
    if pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
