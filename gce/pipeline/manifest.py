"""The file manifest of a stored artifact: what "complete" means for the artifact store.

Every artifact directory holds :data:`MANIFEST`, written last into the temporary directory
before it is renamed into place: the relative path, size and sha256 of every other file in it
(``artifact.json`` included). :func:`check` compares a directory with its manifest, sizes
always (cheap: one ``stat`` per file) and contents when asked (sha256 of every file). A file
that is missing, of another size or of other content, a manifest that does not parse, and a
directory without a manifest (written by a gce before manifests existed) are all reported as
:class:`DamagedArtifactError`, so the store never hands out a directory that would crash a
later stage or, worse, give other numbers.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from gce.errors import UserError

MANIFEST = "manifest.sha256.json"
"""The manifest's file name inside an artifact directory."""
MANIFEST_FORMAT = "gce-artifact-manifest"
MANIFEST_VERSION = 1
_CHUNK = 1 << 20


class DamagedArtifactError(UserError):
    """A stored artifact does not match its manifest (or has none); it is never reused.

    Args:
        path: The artifact directory.
        problem: What is wrong, e.g. ``"network.pt is missing"``.
        fix: How to rebuild it (the store does not know the recipe; the pipeline does).
    """

    def __init__(self, path: Path, problem: str, fix: str | None = None) -> None:
        self.path, self.problem = Path(path), problem
        self.fix = fix or "rerun its stage with --force to rebuild it (e.g. `gce fit RECIPE "
        "--stage STAGE --force`)"
        super().__init__(
            f"{self.path}: damaged artifact, not reused: {problem}. Nothing was read from it; "
            f"{self.fix}."
        )

    def with_fix(self, fix: str) -> DamagedArtifactError:
        """The same error with a fix naming the recipe and stage."""
        return DamagedArtifactError(self.path, self.problem, fix)


def sha256_file(path: Path) -> str:
    """Return the hex sha256 of a file's content, read in 1 MiB chunks."""
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        while chunk := handle.read(_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def build(directory: Path) -> dict[str, Any]:
    """Return the manifest of every file under ``directory`` (except the manifest itself)."""
    files = {}
    for path in sorted(p for p in directory.rglob("*") if p.is_file()):
        relative = path.relative_to(directory).as_posix()
        if relative != MANIFEST:
            files[relative] = {"size": path.stat().st_size, "sha256": sha256_file(path)}
    return {"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "files": files}


def write(directory: Path) -> bytes:
    """Write the manifest of ``directory`` into it; return the bytes written."""
    text = json.dumps(build(directory), indent=1, sort_keys=True).encode()
    (directory / MANIFEST).write_bytes(text)
    return text


def read(directory: Path) -> tuple[dict[str, dict[str, Any]], bytes]:
    """Return the manifest's ``files`` table and its raw bytes.

    Raises:
        DamagedArtifactError: The manifest is missing, unreadable or not a gce manifest.
    """
    path = directory / MANIFEST
    if not path.is_file():
        raise DamagedArtifactError(
            directory,
            f"it has no file manifest ({MANIFEST}), so whether its files are whole cannot be "
            "checked (written by an older gce, which kept no manifests)",
        )
    raw = path.read_bytes()
    try:
        content = json.loads(raw)
    except (ValueError, UnicodeDecodeError) as error:
        raise DamagedArtifactError(directory, f"{MANIFEST} is not valid JSON ({error})") from None
    files = content.get("files") if isinstance(content, dict) else None
    if (
        not isinstance(files, dict)
        or content.get("format") != MANIFEST_FORMAT
        or content.get("version") != MANIFEST_VERSION
        or not all(
            isinstance(entry, dict)
            and isinstance(entry.get("size"), int)
            and isinstance(entry.get("sha256"), str)
            for entry in files.values()
        )
    ):
        raise DamagedArtifactError(
            directory,
            f"{MANIFEST} is not a {MANIFEST_FORMAT} version {MANIFEST_VERSION} manifest",
        )
    return files, raw


def check(directory: Path, contents: bool) -> bytes:
    """Check ``directory`` against its manifest; return the manifest's bytes.

    Args:
        directory: The artifact directory.
        contents: Also compare every file's sha256 (else sizes only).

    Raises:
        DamagedArtifactError: The first problem found.
    """
    files, raw = read(directory)
    for relative, entry in files.items():
        path = directory / relative
        if not path.is_file():
            raise DamagedArtifactError(directory, f"{relative} is missing")
        size = path.stat().st_size
        if size != entry["size"]:
            raise DamagedArtifactError(
                directory,
                f"{relative} has {size} bytes, its manifest says {entry['size']} (truncated or "
                "replaced)",
            )
    if contents:
        for relative, entry in files.items():
            if sha256_file(directory / relative) != entry["sha256"]:
                raise DamagedArtifactError(
                    directory,
                    f"the content of {relative} differs from its manifest (sha256 mismatch: "
                    "modified after it was written)",
                )
    return raw
