"""The one table of the C entry points: every exported function's name, return type and parameters.

ctypes trusts whatever argument list it is given: a parameter left out, two swapped or a pointer
passed as a count reads or writes the wrong memory without an error. So the loader takes every
``argtypes``/``restype`` from :data:`KERNELS`, callers name each argument (:meth:`Kernel.arguments`
refuses a missing or unknown name), and ``tests/ops/test_native_signatures.py`` parses the C
definitions in ``sparse_max.c`` and ``knn.c`` and checks that they match this table: the same
functions, and for each the same parameter names and C types in the same order.

Parameter types are written as in C. ``T`` stands for the element type of the functions whose
name ends in ``{S}``: ``float`` for the suffix ``f32``, ``double`` for ``f64``. Each kernel's
first two parameters are the half-open range ``[start, stop)`` of rows (or columns) that one
thread of the pool computes; :func:`hspose.ops.native.pool.run_split` supplies them.
"""

from __future__ import annotations

import ctypes
import re
from dataclasses import dataclass

__all__ = ["KERNELS", "ELEMENT_TYPES", "Kernel", "expanded", "ctype", "split_parameter", "bind"]

# Suffix → the C element type T of the dtype-generic kernels.
ELEMENT_TYPES = {"f32": "float", "f64": "double"}

KERNELS: dict[str, tuple[str, tuple[str, ...]]] = {
    "hspose_native_abi": ("int", ()),
    "response_forward_{S}": ("int", (
        "int64_t r0", "int64_t r1", "int64_t k", "int64_t sc", "const T *dirs", "const T *kernel",
        "const int64_t *idx", "const T *support", "int64_t ss", "T *out", "uint8_t *winner")),
    "response_backward_{S}": ("int", (
        "int64_t c0", "int64_t c1", "int64_t rows", "int64_t k", "int64_t sc", "const T *dirs",
        "const T *kernel", "const int64_t *idx", "const uint8_t *winner", "const T *support", "int64_t ss",
        "const T *grad_out", "T *grad_kernel", "T *grad_support")),
    "gather_max_forward_{S}": ("int", (
        "int64_t r0", "int64_t r1", "int64_t k", "int64_t ch", "const T *features", "const int64_t *idx",
        "T *out", "uint8_t *winner")),
    "gather_max_backward_{S}": ("int", (
        "int64_t c0", "int64_t c1", "int64_t rows", "int64_t k", "int64_t ch", "const int64_t *idx",
        "const uint8_t *winner", "const T *grad_out", "T *grad_features")),
    "gather_add_{S}": ("int", (
        "int64_t r0", "int64_t r1", "int64_t ch", "T *out", "const T *source", "const int64_t *index")),
    "add_rows_{S}": ("int", (
        "int64_t r0", "int64_t r1", "int64_t ch", "int64_t rows_per_object", "T *out", "const T *first",
        "const int64_t *first_index", "const T *second", "const int64_t *second_index", "const T *per_object",
        "int64_t per_object_stride", "int64_t relu")),
    "knn_select_f64": ("int", (
        "int64_t r0", "int64_t r1", "int64_t n", "int64_t m", "int64_t k", "int64_t exclude_self",
        "const double *gram", "const double *row_norm", "const double *col_term", "int64_t *out")),
    "knn_select_points_f64": ("int", (
        "int64_t r0", "int64_t r1", "int64_t n", "int64_t m", "int64_t dim", "int64_t k", "int64_t exclude_self",
        "const double *x", "const double *y_t", "const double *row_norm", "const double *col_term",
        "int64_t *out")),
}

_SCALARS = {"int": ctypes.c_int, "int64_t": ctypes.c_int64}
_PARAMETER = re.compile(r"^(?P<type>.*?)\s*(?P<name>\w+)$")


def ctype(c_type: str):
    """The ctypes type of a C parameter type: a pointer of any kind is an address (``c_void_p``)."""
    c_type = " ".join(c_type.replace("*", " * ").split())
    if c_type.endswith("*"):
        return ctypes.c_void_p
    if c_type not in _SCALARS:
        raise ValueError(f"no ctypes type for the C type {c_type!r}")
    return _SCALARS[c_type]


def split_parameter(parameter: str) -> tuple[str, str]:
    """``"const T *dirs"`` → (``"const T *"``, ``"dirs"``), the type with single spaces."""
    match = _PARAMETER.match(parameter.strip())
    if match is None:
        raise ValueError(f"not a C parameter: {parameter!r}")
    return " ".join(match["type"].replace("*", " * ").split()), match["name"]


def expanded() -> dict[str, tuple[str, tuple[tuple[str, str], ...]]]:
    """Every exported C function: name → (return type, ((parameter type, name), ...)), with ``T``
    replaced by each suffix's element type."""
    out = {}
    for name, (restype, parameters) in KERNELS.items():
        for suffix, element in (ELEMENT_TYPES.items() if "{S}" in name else [("", "")]):
            typed = []
            for parameter in parameters:
                c_type, parameter_name = split_parameter(parameter)
                typed.append((re.sub(r"\bT\b", element, c_type) if element else c_type, parameter_name))
            out[name.format(S=suffix)] = (restype, tuple(typed))
    return out


@dataclass(frozen=True)
class Kernel:
    """One loaded entry point and its parameter names (from :data:`KERNELS`)."""

    function: object  # the ctypes function, argtypes and restype set
    names: tuple[str, ...]

    def arguments(self, given: dict[str, object]) -> tuple:
        """The values of every parameter after the range ``[start, stop)``, in the C order."""
        expected = self.names[2:]
        if set(given) != set(expected):
            missing, unknown = sorted(set(expected) - set(given)), sorted(set(given) - set(expected))
            raise TypeError(f"native kernel {self.function.__name__}: missing {missing}, unknown {unknown}")
        return tuple(given[name] for name in expected)


def bind(library: ctypes.CDLL) -> dict[str, Kernel]:
    """Set every entry point's ``argtypes``/``restype`` from the table; name → :class:`Kernel`."""
    kernels = {}
    for name, (restype, parameters) in expanded().items():
        function = getattr(library, name)
        function.argtypes = [ctype(c_type) for c_type, _ in parameters]
        function.restype = ctype(restype)
        kernels[name] = Kernel(function, tuple(parameter_name for _, parameter_name in parameters))
    return kernels
