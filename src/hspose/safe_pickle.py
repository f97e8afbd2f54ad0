"""Unpickling that never runs code: the one reader of every pickle hspose opens.

A pickle is a program: each global it names is imported and may be called with arguments the
file chooses (``os.system``, ``builtins.eval``, ``subprocess.Popen``…). :func:`load` resolves a
global only when it is on a short table of names that rebuild plain data and do nothing else:

- numpy arrays (``_reconstruct`` / ``_frombuffer`` into ``ndarray``), dtypes and scalars, under
  the numpy 1 (``numpy.core``) and numpy 2 (``numpy._core``) module names;
- the builtin containers and scalars that older protocols spell as calls (``set``, ``frozenset``,
  ``complex``, ``bytearray``…) and ``collections.OrderedDict``;
- ``_codecs.encode`` with a latin-1 codec only, which protocol 0-2 pickles use for ``bytes``.

numpy's own reconstruction is not trusted either: ``dtype.__setstate__`` takes flags and sizes
from the file (flags that hide an object field make numpy read raw bytes as object pointers), so
dtypes and arrays are built through :class:`DTypeSpec` and :class:`ArraySpec`, which apply a
state once and refuse a dtype that its own description does not rebuild exactly.

Python 2 pickles (the NOCS downloads) load with ``encoding="latin1"``. Anything else (any other
global, a persistent id) raises :class:`UnsafePickleError`, a ``ValueError`` naming the file and
the refused global, before any of the file's code could run. The names are looked up in the
table, never imported by name, so even the import of a module the file names does not happen.
"""

from __future__ import annotations

import _compat_pickle
import collections
import io
import os
import pickle
from pathlib import Path
from typing import Any, BinaryIO

__all__ = ["UnsafePickleError", "load", "loads", "load_path", "allowed_globals", "numpy_globals", "materialize",
           "python3_name", "ArraySpec", "DTypeSpec"]

_LATIN1 = {"latin1", "latin-1", "latin_1", "iso-8859-1", "iso8859-1", "l1"}


class UnsafePickleError(ValueError):
    """A pickle names a global outside the allowed table; nothing of it was run."""

    def __init__(self, source: str, global_name: str, reason: str = "", hint: str | None = None):
        self.source, self.global_name = source, global_name
        detail = f" ({reason})" if reason else ""
        hint = hint or ("only numpy arrays, dtypes and scalars and builtin containers and scalars are read "
                        "from a pickle (loading it would run code or build other objects)")
        super().__init__(f"{source}: refused to unpickle the global {global_name}{detail}: {hint}")


class _Refused(UnsafePickleError):
    """Raised inside the unpickler; :func:`load` names the file in the UnsafePickleError it becomes."""

    def __init__(self, global_name: str, reason: str = ""):
        super().__init__("<pickle>", global_name, reason)
        self.reason = reason


def python3_name(module: str, name: str) -> tuple[str, str]:
    """The Python 3 spelling of a global a Python 2 pickle names (the stdlib unpickler's mapping)."""
    if (module, name) in _compat_pickle.NAME_MAPPING:
        return _compat_pickle.NAME_MAPPING[(module, name)]
    return _compat_pickle.IMPORT_MAPPING.get(module, module), name


def _encode(text, encoding="utf-8", errors="strict"):
    """``_codecs.encode`` as protocol 2 uses it for bytes: a str through latin-1, nothing else."""
    if not isinstance(text, str) or str(encoding).lower() not in _LATIN1 or errors != "strict":
        raise _Refused("_codecs.encode", f"codec {encoding!r} on a {type(text).__name__}")
    return text.encode("latin1")


def _multiarray():
    try:  # numpy 2
        from numpy._core import multiarray, numeric
    except ImportError:  # numpy 1
        from numpy.core import multiarray, numeric
    return multiarray, numeric


class _NDArrayType:
    """What ``numpy.ndarray`` resolves to: the subtype argument of ``_reconstruct``, not callable
    (the real constructor takes a buffer, offset and strides from its caller)."""

    def __repr__(self) -> str:
        return "numpy.ndarray"


_NDARRAY = _NDArrayType()


def _canonical_dtype(dtype):
    """The dtype rebuilt from its public description (what a well-formed pickle gives)."""
    import numpy as np

    if dtype.names is None and dtype.subdtype is not None:
        base, shape = dtype.subdtype
        return np.dtype((_canonical_dtype(base), shape))
    if dtype.names is not None:
        return np.dtype(np.lib.format.descr_to_dtype(dtype.descr), align=dtype.isalignedstruct)
    return np.dtype(dtype.str)


class DTypeSpec:
    """``numpy.dtype(...)`` as a pickle asks for it, built only when first used.

    A pickle sets a dtype's state (byte order, fields, item size, flags) through
    ``dtype.__setstate__``, which trusts it: flags that hide an object field let raw bytes be read
    as object pointers, a larger item size reads past a buffer. So the state is applied to a fresh
    dtype once, and the result must equal the dtype its own description rebuilds, flags and size
    included; any other is refused.
    """

    def __init__(self, obj, align=False, copy=False):
        if not isinstance(obj, str):
            raise _Refused("numpy dtype", f"of a {type(obj).__name__}")
        self.args, self.state, self._dtype = (obj, bool(align), bool(copy)), None, None

    def __setstate__(self, state) -> None:
        if self.state is not None or self._dtype is not None:
            raise _Refused("numpy dtype", "its state set twice")
        self.state = state

    def resolve(self):
        import numpy as np

        if self._dtype is None:
            try:
                dtype = np.dtype(*self.args)
                if self.state is not None:
                    dtype.__setstate__(_materialize(self.state, {}))
                canonical = _canonical_dtype(dtype)
            except _Refused:
                raise
            except Exception as error:
                raise _Refused("numpy dtype", f"{self.args[0]!r} with state {self.state!r}: {error}") from None
            if (canonical != dtype or canonical.flags != dtype.flags or canonical.itemsize != dtype.itemsize
                    or canonical.alignment != dtype.alignment or canonical.hasobject != dtype.hasobject):
                raise _Refused("numpy dtype", f"{self.args[0]!r} with inconsistent state {self.state!r}")
            self._dtype = dtype
        return self._dtype


class ArraySpec:
    """``numpy._reconstruct(ndarray, ...)`` plus its ``__setstate__``: the array is built from the
    state with a checked dtype (object arrays from a list of already-checked items only)."""

    def __init__(self, subtype, shape, typecode):
        if subtype is not _NDARRAY:
            raise _Refused("numpy _reconstruct", f"of {subtype!r}, not ndarray")
        multiarray, _ = _multiarray()
        import numpy as np

        self.array = multiarray._reconstruct(np.ndarray, (0,), b"b")
        self._set = False

    def __setstate__(self, state) -> None:
        if self._set:
            raise _Refused("numpy ndarray", "its state set twice")
        self._set = True
        if not isinstance(state, tuple) or len(state) not in (4, 5):
            raise _Refused("numpy ndarray", "a state that is not (version, shape, dtype, fortran, data)")
        *head, dtype, fortran, data = state
        if not isinstance(dtype, DTypeSpec):
            raise _Refused("numpy ndarray", f"with a {type(dtype).__name__} for its dtype")
        dtype = dtype.resolve()
        if dtype.hasobject:
            if not isinstance(data, list):
                raise _Refused("numpy ndarray", "of objects from raw bytes")
            data = _materialize(data, {})
        elif not isinstance(data, (bytes, bytearray, str)):
            raise _Refused("numpy ndarray", f"with {type(data).__name__} data")
        self.array.__setstate__((*head, dtype, bool(fortran), data))


def _scalar(dtype, data=None):
    multiarray, _ = _multiarray()
    dtype = dtype.resolve() if isinstance(dtype, DTypeSpec) else None
    if dtype is None or dtype.hasobject or not isinstance(data, (bytes, str)):
        raise _Refused("numpy scalar", f"of dtype {dtype!r}")
    return multiarray.scalar(dtype, data)


def _frombuffer(buffer, dtype, shape, order):
    _, numeric = _multiarray()
    dtype = dtype.resolve() if isinstance(dtype, DTypeSpec) else None
    if dtype is None or dtype.hasobject:
        raise _Refused("numpy _frombuffer", f"of dtype {dtype!r}")
    return numeric._frombuffer(buffer, dtype, shape, order)


def _materialize(value, memo: dict):
    """``value`` with every spec replaced by the array or dtype it describes (containers rebuilt
    or updated in place; shared and cyclic references kept)."""
    key = id(value)
    if key in memo:
        return memo[key]
    if isinstance(value, ArraySpec):
        result = value.array
    elif isinstance(value, DTypeSpec):
        result = value.resolve()
    elif isinstance(value, dict):
        memo[key] = value
        items = [(_materialize(k, memo), _materialize(v, memo)) for k, v in value.items()]
        value.clear()
        value.update(items)
        return value
    elif isinstance(value, list):
        memo[key] = value
        value[:] = [_materialize(item, memo) for item in value]
        return value
    elif isinstance(value, tuple):
        result = tuple(_materialize(item, memo) for item in value)
        result = value if all(a is b for a, b in zip(result, value)) else result
    elif isinstance(value, (set, frozenset)):
        result = type(value)(_materialize(item, memo) for item in value)
    else:
        return value
    memo[key] = result
    return result


def materialize(value):
    """The public form of the spec replacement, for readers that drive their own unpickler
    (:mod:`hspose.checkpoint` passes :func:`numpy_globals` to ``torch.load``)."""
    return _materialize(value, {})


def numpy_globals() -> dict[str, Any]:
    """``module.name`` → the checked constructor of every numpy global a data pickle uses."""
    table: dict[str, Any] = {"numpy.ndarray": _NDARRAY, "numpy.dtype": DTypeSpec}
    for package in ("numpy.core", "numpy._core"):
        table[f"{package}.multiarray._reconstruct"] = ArraySpec
        table[f"{package}.multiarray.scalar"] = _scalar
        table[f"{package}.numeric._frombuffer"] = _frombuffer
    return table


def _numpy_globals() -> dict[tuple[str, str], Any]:
    return {tuple(name.rsplit(".", 1)): value for name, value in numpy_globals().items()}


_TABLE: dict[tuple[str, str], Any] | None = None


def allowed_globals() -> dict[tuple[str, str], Any]:
    """(module, name) → the object a pickle may name; a copy of the table, built on first use."""
    global _TABLE
    if _TABLE is None:
        table = {("builtins", name): getattr(__import__("builtins"), name)
                 for name in ("set", "frozenset", "complex", "bytearray", "bytes", "list", "dict", "tuple",
                              "int", "float", "bool", "str")}
        table[("collections", "OrderedDict")] = collections.OrderedDict
        table[("_codecs", "encode")] = _encode
        table.update(_numpy_globals())
        _TABLE = table
    return dict(_TABLE)


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        module, name = python3_name(module, name)  # a lookup in the table, never an import
        allowed = allowed_globals() if _TABLE is None else _TABLE
        try:
            return allowed[(module, name)]
        except (KeyError, TypeError):
            raise _Refused(f"{module}.{name}") from None

    def persistent_load(self, pid):
        raise _Refused("a persistent id", "objects stored outside the pickle are not read")


def load(handle: BinaryIO, *, source: str | os.PathLike | None = None, encoding: str = "ASCII") -> Any:
    """Unpickle one object from ``handle`` through the allowed table (see the module docstring).

    ``source`` names the file in errors (default: the handle's ``name``); ``encoding="latin1"``
    reads Python 2 pickles of numpy arrays. Raises :class:`UnsafePickleError` for a refused
    global; the usual pickle errors (``EOFError``, ``pickle.UnpicklingError``…) for a damaged file.
    """
    name = str(source if source is not None else getattr(handle, "name", "<pickle>"))
    try:
        return _materialize(_RestrictedUnpickler(handle, encoding=encoding).load(), {})
    except _Refused as refused:
        raise UnsafePickleError(name, refused.global_name, refused.reason) from None


def loads(data: bytes, *, source: str | os.PathLike | None = None, encoding: str = "ASCII") -> Any:
    """:func:`load` of a bytes object."""
    return load(io.BytesIO(data), source=source if source is not None else "<bytes>", encoding=encoding)


def load_path(path: str | os.PathLike, *, encoding: str = "ASCII") -> Any:
    """:func:`load` of the file ``path``."""
    path = Path(path)
    with open(path, "rb") as handle:
        return load(handle, source=path, encoding=encoding)
