"""Restricted unpickling for untrusted files (result pickles, dataset labels).

Pickles from datasets and other methods' result folders are untrusted input: a plain
``pickle.load`` executes whatever the file asks for. :func:`load` admits only builtin
containers and scalars and the numpy objects needed to rebuild arrays, dtypes and scalars;
anything else (a code object, ``os.system``, an arbitrary class) is refused with a
:class:`~gce.errors.UserError` naming the file and the refused global.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any

from gce.errors import UserError

_ALLOWED_GLOBALS: frozenset[tuple[str, str]] = frozenset(
    {
        ("builtins", "dict"),
        ("builtins", "list"),
        ("builtins", "tuple"),
        ("builtins", "set"),
        ("builtins", "frozenset"),
        ("builtins", "bytearray"),
        ("builtins", "bytes"),
        ("builtins", "str"),
        ("builtins", "int"),
        ("builtins", "float"),
        ("builtins", "complex"),
        ("builtins", "bool"),
        ("builtins", "slice"),
        ("builtins", "range"),
        ("collections", "OrderedDict"),
        ("collections", "defaultdict"),
        ("_codecs", "encode"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy", "core.multiarray._reconstruct"),
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy.core.numeric", "_frombuffer"),
        ("numpy._core.numeric", "_frombuffer"),
    }
)
# numpy scalar/dtype classes pickled by reference, e.g. numpy.dtypes.Float32DType
_ALLOWED_MODULE_PREFIXES: tuple[str, ...] = ("numpy.dtypes",)


class RefusedPickleError(UserError):
    """A pickle asked for a global that the restricted unpickler does not admit."""


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file: io.BufferedIOBase, source: str) -> None:
        super().__init__(file, encoding="latin1")
        self._source = source

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _ALLOWED_GLOBALS or module.startswith(_ALLOWED_MODULE_PREFIXES):
            return super().find_class(module, name)
        raise RefusedPickleError(
            f"{self._source}: refused to unpickle '{module}.{name}'. gce only loads pickles that "
            "hold numpy arrays, numbers, strings and builtin containers (lists, dicts, tuples). "
            "If this file is yours, re-save it with plain numpy arrays and dicts; if it is not, "
            "do not trust it."
        )


def loads(data: bytes, source: str = "<bytes>") -> Any:
    """Unpickle ``data`` with the restricted unpickler.

    Args:
        data: The pickled bytes.
        source: A name for the data used in error messages (usually a file path).

    Returns:
        The unpickled object.

    Raises:
        RefusedPickleError: The pickle references a global outside the allow-list.
        UserError: The data is not a valid pickle (truncated or corrupt).
    """
    try:
        return _RestrictedUnpickler(io.BytesIO(data), source).load()
    except RefusedPickleError:
        raise
    except Exception as error:
        raise UserError(
            f"{source}: not a readable pickle ({type(error).__name__}: {error}). The file is "
            "truncated or corrupt; re-download or re-generate it."
        ) from error


def load(path: str | Path) -> Any:
    """Read and unpickle the file at ``path`` with the restricted unpickler.

    Args:
        path: File to read.

    Returns:
        The unpickled object.

    Raises:
        UserError: The file is missing, corrupt, or holds a refused global.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as error:
        raise UserError(f"{path}: cannot read the file ({error.strerror}).") from error
    return loads(data, source=str(path))
