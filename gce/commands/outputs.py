"""Whether a verb may write its ``--out``: the one rule every verb with an ``--out`` follows.

- Nothing but the stage writers of the pipeline writes inside the artifact store: a target in
  an artifact directory, a stage folder of a store or a store root is refused, ``--force``
  or not (``gce export ART --out ART/network.pt`` would replace the artifact's own weights).
- A verb never overwrites a file it did not write itself unless ``--force`` is given: an
  existing output *file* is refused without ``--force``; an output *folder* that is not empty
  and was not written by the same verb is refused without ``--force``.
- A verb may rewrite its own earlier output folder, which it marks with :data:`MARKER` (the
  verb, the files that were there before it first wrote, and the files it wrote). Rewriting
  first removes the files of its previous run, so a results folder is always written fresh
  (an older result pickle is never mixed into a new table), and keeps everything else.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from pathlib import Path

from gce.config.recipe_schema import STAGE_NAMES
from gce.errors import UserError
from gce.pipeline.manifest import MANIFEST
from gce.pipeline.store import RECORD

MARKER = ".gce-output.json"
"""In every output folder a verb wrote: ``{"verb", "kept", "wrote"}``."""


def store_containing(path: Path) -> Path | None:
    """The artifact directory, stage folder or store root that holds ``path``, if any."""
    for folder in [path.resolve(), *path.resolve().parents]:
        if not folder.is_dir():
            continue
        if (folder / RECORD).is_file() or (folder / MANIFEST).is_file():
            return folder  # an artifact directory
        if folder.name in STAGE_NAMES and any(folder.glob(f"*/{RECORD}")):
            return folder  # a stage folder of a store
        if any(
            (folder / stage).is_dir() and any((folder / stage).glob(f"*/{RECORD}"))
            for stage in STAGE_NAMES
        ):
            return folder  # a store root
    return None


def _refuse_store(path: Path, option: str) -> None:
    store = store_containing(path)
    if store is not None:
        raise UserError(
            f"{option} {path}: inside the artifact store ({store}), where only `gce fit` "
            "writes; writing there would change or hide a stored artifact. Choose a folder "
            "outside the store (e.g. under runs/exports/)."
        )


def claim_file(path: str | Path, force: bool, option: str = "--out") -> Path:
    """Check that a verb may write the file ``path``; return it as a ``Path``.

    Args:
        path: The file to write.
        force: The user passed ``--force`` (replace an existing file).
        option: The command-line option that named it, for messages.

    Raises:
        UserError: It lies in the artifact store, is a folder, or exists without ``force``.
    """
    path = Path(path)
    _refuse_store(path, option)
    if path.is_dir():
        raise UserError(f"{option} {path} is a folder; name a file such as {path / 'model.pt'}.")
    if path.exists() and not force:
        raise UserError(
            f"{option} {path} exists and gce did not write it in this run; pass --force to "
            f"replace it, or choose another {option}."
        )
    return path


def _files(folder: Path) -> set[str]:
    return {
        p.relative_to(folder).as_posix()
        for p in folder.rglob("*")
        if p.is_file() and p.name != MARKER
    }


@contextlib.contextmanager
def output_folder(
    path: str | Path, verb: str, force: bool = False, option: str = "--out"
) -> Iterator[Path]:
    """Claim ``path`` as ``verb``'s output folder for the block; mark it when the block ends.

    Args:
        path: The output folder (created if missing).
        verb: The verb writing it (``"evaluate"``, ``"test"``, ...).
        force: Write into a non-empty folder that another verb or the user filled (files of
            the same names are replaced; the others stay).
        option: The command-line option that named it, for messages.

    A folder this call created is removed again when the block fails before writing a file.

    Raises:
        UserError: It lies in the artifact store, is a file, or holds files this verb did not
            write and ``force`` is not given.
    """
    folder = Path(path)
    _refuse_store(folder, option)
    if folder.exists() and not folder.is_dir():
        raise UserError(f"{option} {folder} is a file; name a folder.")
    created = not folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    marker = folder / MARKER
    previous = _read_marker(marker)
    present = _files(folder)
    if previous is not None and previous.get("verb") == verb:
        kept = set(previous.get("kept", []))
        wrote = previous.get("wrote")
        stale = set(wrote) if isinstance(wrote, list) else present - kept  # cut-off run: all
        for name in sorted(stale & present):
            (folder / name).unlink()
        _prune_empty(folder)
    elif present and not force:
        owner = f"`gce {previous['verb']}`" if previous else "gce did not write them"
        raise UserError(
            f"{option} {folder} already holds {len(present)} file(s) ({owner}), e.g. "
            f"{sorted(present)[0]}; pass --force to write into it anyway, or choose an empty "
            f"or new {option}."
        )
    else:
        kept = present
    _write_marker(marker, verb, kept, None)
    try:
        yield folder
    except BaseException:
        if created and not _files(folder):  # a failed first run leaves no empty folder behind
            marker.unlink(missing_ok=True)
            _prune_empty(folder)
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise
    _write_marker(marker, verb, kept, sorted(_files(folder) - kept))


def _read_marker(marker: Path) -> dict | None:
    try:
        content = json.loads(marker.read_text())
    except (OSError, ValueError):
        return None
    return content if isinstance(content, dict) else None


def _write_marker(marker: Path, verb: str, kept: set[str], wrote: list[str] | None) -> None:
    record = {"verb": verb, "kept": sorted(kept), "wrote": wrote}
    marker.write_text(json.dumps(record, indent=1) + "\n")


def _prune_empty(folder: Path) -> None:
    for sub in sorted((p for p in folder.rglob("*") if p.is_dir()), reverse=True):
        with contextlib.suppress(OSError):
            sub.rmdir()  # only empty ones
