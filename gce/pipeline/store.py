"""The content-addressed artifact store shared by all recipes and sweeps.

A stage's artifact lives in ``<store>/<stage>/<hash>/`` where the hash covers

- the stage's own config section (canonical JSON of the validated dataclass),
- the hashes of the artifacts the stage consumes,
- a fingerprint of its data's content (a manifest's bytes, or every file's relative path,
  size and sha256; never the data's location or file times), and
- the code that computes it: gce's code version of the stage and the distribution and version
  of every third-party plugin it uses (:mod:`gce.pipeline.provenance`),

so an artifact is reused by every recipe and sweep point that would compute the same thing,
and changing a pose option never retrains the shape stages. An artifact is written into a
temporary sibling directory and renamed into place only when complete: a directory under its
final name is always whole, and a crashed run leaves only a ``.tmp-*`` directory that is
never read (and is cleaned on the next write of the same artifact). The record
``artifact.json`` and then the file manifest (:mod:`gce.pipeline.manifest`: path, size and
sha256 of every file) are written last, and the renames run with SIGINT / SIGTERM held
(:func:`gce.tasks.interrupt.deferred`). :meth:`ArtifactStore.get` hands out an artifact only
when it matches its manifest: sizes on every reuse, contents (sha256) on its first reuse and
whenever the store verifies (``gce fit --verify``). A damaged artifact, or one without a
manifest, raises :class:`~gce.pipeline.manifest.DamagedArtifactError` and is never reused.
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
from gce.config.schema import HASH_OMITS_DEFAULT
from gce.errors import DataError
from gce.pipeline import manifest as file_manifest
from gce.pipeline.manifest import DamagedArtifactError
from gce.tasks.interrupt import deferred

MANIFEST_NAMES = ("manifest.json", "MANIFEST.json", "synthcat.json")
"""A data root holding one of these is fingerprinted by the manifest's content alone."""

FINGERPRINT_CACHE = ".fingerprints"
"""Folder of the store that caches data files' sha256 (by path, size and mtime)."""

RECORD = "artifact.json"
HASH_LENGTH = 16
VERIFIED = ".verified"
"""Beside the manifest: the sha256 of the manifest whose contents were last checked in full."""


def canonical_json(value: Any) -> str:
    """Serialise dataclasses, mappings and sequences deterministically (sorted keys).

    A dataclass field declared with :func:`gce.config.schema.added_option` is left out while it
    holds its default, so that adding an option does not change existing artifacts' hashes.
    """
    return json.dumps(_plain(value), sort_keys=True, separators=(",", ":"))


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {
            f.name: _plain(getattr(value, f.name))
            for f in dataclasses.fields(value)
            if not (f.metadata.get(HASH_OMITS_DEFAULT) and getattr(value, f.name) == f.default)
        }
    if hasattr(value, "node") and callable(value.node):  # a recipe ComponentSpec
        return _plain(value.node())
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


def fingerprint_data(
    paths: Sequence[str | Path],
    cache: str | Path | None = None,
    exclude: Sequence[str | Path] = (),
) -> str:
    """Fingerprint the content of data roots, never their location or file times.

    Each path contributes, in order, either the bytes of its manifest (a directory holding one
    of :data:`MANIFEST_NAMES`, e.g. SynthCat's ``synthcat.json``: it states what the folder
    holds), or the relative path, size and sha256 of every file below it (a file: its size and
    sha256). The same data in another clone, after a copy or a ``touch``, gives the
    same fingerprint, so a table in a README can be tied to an artifact.

    Args:
        paths: Files or directories the stage reads.
        cache: A directory where the files' sha256 are cached by path, size and mtime (the
            store's ``.fingerprints``), so that only new or changed files are read again.
        exclude: Directories to skip when they lie below a data root (the runs folder).

    Raises:
        DataError: A path does not exist.
    """
    digest = hashlib.sha256()
    skipped = [Path(p).resolve() for p in exclude]
    for raw in paths:
        path = Path(raw)
        if not path.exists():
            raise DataError(
                f"data path {path} does not exist. Check the recipe's data root (and run "
                "`gce data check` on it)."
            )
        manifest = next((path / n for n in MANIFEST_NAMES if (path / n).is_file()), None)
        if manifest is not None:
            digest.update(f"manifest:{manifest.name}\0".encode() + manifest.read_bytes() + b"\n")
            continue
        skip = [e for e in skipped if e == path.resolve()]
        if skip:
            raise DataError(
                f"data path {path} is also where gce writes its runs or artifacts; set the "
                "recipe's paths.runs (and paths.artifacts) to a folder outside the data."
            )
        digest.update(b"files:\n")
        hashes = _FileHashCache(path, cache)
        for relative, file in _data_files(path, skipped):
            stat = file.stat()
            digest.update(f"{relative}\0{stat.st_size}\0{hashes.sha256(relative, file)}\n".encode())
        hashes.save()
    return digest.hexdigest()


def _data_files(path: Path, skipped: Sequence[Path]) -> list[tuple[str, Path]]:
    """``(relative posix path, file)`` of every file below ``path``, outside ``skipped``."""
    if path.is_file():
        return [(".", path)]  # a file's content alone: renaming it changes nothing
    files = []
    seen = {path.resolve()}  # symlinked folders are followed once (no cycles)
    for directory, subdirs, names in os.walk(path, followlinks=True):
        here = Path(directory)
        kept = []
        for name in sorted(subdirs):
            real = (here / name).resolve()
            if real not in skipped and real not in seen:
                seen.add(real)
                kept.append(name)
        subdirs[:] = kept
        for name in names:
            file = here / name
            if file.is_file():
                files.append((file.relative_to(path).as_posix(), file))
    return sorted(files)


class _FileHashCache:
    """sha256 of a data root's files, kept in ``<cache>/<hash of the root's path>.json``.

    The cache is keyed by location (it is only a cache: the fingerprint itself holds no path)
    and an entry is reused only while the file's size and mtime are unchanged.
    """

    def __init__(self, root: Path, cache: str | Path | None) -> None:
        self.path: Path | None = None
        self.root = str(root.resolve())
        self.entries: dict[str, list[Any]] = {}
        self.changed = False
        if cache is not None:
            key = hashlib.sha256(str(root.resolve()).encode()).hexdigest()[:HASH_LENGTH]
            self.path = Path(cache) / f"{key}.json"
            with contextlib.suppress(OSError, ValueError):
                loaded = json.loads(self.path.read_text())
                if isinstance(loaded, dict) and loaded.get("root") == str(root.resolve()):
                    self.entries = dict(loaded.get("files", {}))

    def sha256(self, relative: str, file: Path) -> str:
        stat = file.stat()
        entry = self.entries.get(relative)
        if entry is not None and entry[:2] == [stat.st_size, stat.st_mtime_ns]:
            return str(entry[2])
        digest = hashlib.sha256()
        with open(file, "rb") as stream:
            for chunk in iter(lambda: stream.read(1 << 20), b""):
                digest.update(chunk)
        value = digest.hexdigest()
        self.entries[relative] = [stat.st_size, stat.st_mtime_ns, value]
        self.changed = True
        return value

    def save(self) -> None:
        if self.path is None or not self.changed:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.tmp-{os.getpid()}")
        tmp.write_text(json.dumps({"root": self.root, "files": self.entries}))
        tmp.replace(self.path)


DATA_LOCATION = "<data>"
"""What a config value naming a fingerprinted data path is hashed as (its content is hashed)."""


def without_locations(config: Any, paths: Sequence[str | Path]) -> Any:
    """The plain config with every string that names one of ``paths`` replaced.

    The data root and a weights file enter the hash through :func:`fingerprint_data`, by
    content; the config's copy of their location must not enter it again.
    """
    located = {str(Path(p).resolve()) for p in paths}

    def strip(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: strip(v) for k, v in value.items()}
        if isinstance(value, list):
            return [strip(v) for v in value]
        if isinstance(value, str) and value and str(Path(value).resolve()) in located:
            return DATA_LOCATION
        return value

    return strip(json.loads(canonical_json(config)))


def artifact_hash(
    stage: str,
    config: Any,
    inputs: Mapping[str, str],
    data: str,
    code: Mapping[str, Any] | None = None,
) -> str:
    """Return the content hash of a stage's artifact.

    Args:
        stage: Stage name.
        config: The stage's own validated config section.
        inputs: Stage name -> hash of every artifact the stage consumes.
        data: Fingerprint of the stage's data (:func:`fingerprint_data`).
        code: The code that computes it: gce's code version of the stage and the third-party
            plugins it uses (:func:`gce.pipeline.provenance.plugin_code`).
    """
    payload = canonical_json(
        {
            "stage": stage,
            "config": config,
            "inputs": dict(inputs),
            "data": data,
            "code": dict(code or {}),
        }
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
        verify: Check every file's sha256 on every :meth:`get` (``gce fit --verify``), not only
            on an artifact's first reuse.
    """

    def __init__(self, root: str | Path, verify: bool = False) -> None:
        self.root = Path(root)
        self.verify = verify

    def path(self, stage: str, digest: str) -> Path:
        """Return where the artifact ``stage/digest`` lives (whether or not it exists)."""
        return self.root / stage / digest

    def get(self, stage: str, digest: str) -> Artifact | None:
        """Return the artifact ``stage/digest`` once it matches its manifest; None if absent.

        Sizes are checked every time; contents on the first reuse (then remembered in
        :data:`VERIFIED`) and always when the store verifies.

        Raises:
            DamagedArtifactError: The directory exists but a file is missing, truncated or
                changed, its manifest is unreadable, or it has none (an older gce's artifact).
        """
        path = self.path(stage, digest)
        if not path.is_dir():
            return None
        marker = path / VERIFIED
        try:
            known = marker.read_text().strip()
        except (OSError, UnicodeDecodeError):
            known = None
        raw = file_manifest.check(path, contents=False)
        fingerprint = hashlib.sha256(raw).hexdigest()
        if self.verify or known != fingerprint:
            file_manifest.check(path, contents=True)
            with contextlib.suppress(OSError):  # a read-only store verifies every time
                marker.write_text(fingerprint + "\n")
        artifact = Artifact(stage, digest, path)
        try:
            record = artifact.record()
        except ValueError as error:  # unreachable unless the manifest was rewritten as well
            raise DamagedArtifactError(path, f"{RECORD} is not valid JSON ({error})") from None
        if not isinstance(record, dict) or record.get("hash") != digest:
            raise DamagedArtifactError(path, f"{RECORD} is not the record of artifact {digest}")
        return artifact

    def has(self, stage: str, digest: str) -> bool:
        """Whether a whole artifact ``stage/digest`` is stored (False when absent or damaged)."""
        try:
            return self.get(stage, digest) is not None
        except DamagedArtifactError:
            return False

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
            file_manifest.write(temporary)  # last: it vouches for every file above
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
