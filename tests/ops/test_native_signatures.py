"""The typed table of the C entry points (hspose.ops.native.signatures) against the C sources.

The C files are read as text: comments dropped, line continuations joined, the kernel macros
expanded for each of their invocations, and every function definition that is not ``static``
collected with its return type and parameters. The table must list exactly those functions, each
with the same parameter names and types in the same order, so a kernel that gains, loses or
reorders a parameter fails here instead of reading the wrong memory through ctypes.
"""

import ctypes
import re

import pytest

from hspose.ops import native
from hspose.ops.native import signatures

_MACRO = re.compile(r"#define\s+(\w+)\(([^)]*)\)\s*(.*)")
_DECLARATOR = re.compile(r"(?P<restype>[\w\s]*?\w)\s+(?P<name>\w+)\s*\((?P<parameters>[^()]*)\)")


def _clean(text: str) -> str:
    text = re.sub(r"/\*.*?\*/", " ", text, flags=re.S)
    text = re.sub(r"//[^\n]*", " ", text)
    return text.replace("\\\n", " ")


def _expand(text: str) -> str:
    """Every macro with parameters replaced by its body at each invocation (one level, as the sources use)."""
    macros, kept = {}, []
    for line in text.splitlines():
        match = _MACRO.match(line.strip())
        if match:
            macros[match[1]] = ([p.strip() for p in match[2].split(",")], match[3])
        else:
            kept.append(line)
    out = []
    for line in kept:
        call = re.fullmatch(r"\s*(\w+)\(([^)]*)\)\s*;?\s*", line)
        if call and call[1] in macros:
            parameters, body = macros[call[1]]
            values = [v.strip() for v in call[2].split(",")]
            for parameter, value in zip(parameters, values, strict=True):
                body = re.sub(rf"\b{parameter}\b", value, body)
            line = body.replace("##", "")  # token pasting: response_forward_##S → response_forward_f32
        out.append(line)
    return "\n".join(out)


def _top_level_definitions(text: str):
    """The text before each ``{`` that opens a block at file level (function heads, typedef enums...)."""
    depth, start = 0, 0
    for position, char in enumerate(text):
        if char == "{":
            if depth == 0:
                yield " ".join(text[start:position].split())
            depth += 1
        elif char == "}":
            depth -= 1
            if depth == 0:
                start = position + 1
        elif char == ";" and depth == 0:
            start = position + 1
        elif char == "\n" and depth == 0 and text[start:position].lstrip().startswith("#"):
            start = position + 1  # a preprocessor line ends at its newline


def exported_functions() -> dict[str, tuple[str, tuple[tuple[str, str], ...]]]:
    """name → (return type, ((type, name), ...)) of every non-static function the C sources define."""
    found = {}
    for source in native.SOURCES:
        text = _expand(_clean(source.read_text()))
        for head in _top_level_definitions(text):
            match = _DECLARATOR.fullmatch(head)
            if match is None or "static" in match["restype"].split():
                continue  # a typedef, an enum, a static helper
            restype, name, parameters = match["restype"], match["name"], match["parameters"].strip()
            typed = () if parameters in ("", "void") else tuple(
                signatures.split_parameter(p) for p in parameters.split(","))
            assert name not in found, f"{name} defined twice"
            found[name] = (restype, typed)
    return found


def test_the_parser_reads_the_kernels_of_both_sources():
    found = exported_functions()
    assert {"response_forward_f32", "response_forward_f64", "knn_select_f64", "hspose_native_abi"} <= set(found)
    assert found["knn_select_f64"][1][:3] == (("int64_t", "r0"), ("int64_t", "r1"), ("int64_t", "n"))
    assert found["gather_add_f32"][1][3] == ("float *", "out")  # T of the f32 expansion
    assert "pre_f32" not in found and "select_row" not in found  # static helpers are not entry points


def test_the_table_matches_the_c_definitions():
    table, found = signatures.expanded(), exported_functions()
    assert sorted(table) == sorted(found)
    for name, (restype, parameters) in table.items():
        assert found[name][0] == restype, name
        assert found[name][1] == parameters, name


def test_every_c_type_of_the_table_has_a_ctypes_type():
    for restype, parameters in signatures.expanded().values():
        assert signatures.ctype(restype) is ctypes.c_int
        for c_type, _ in parameters:
            assert signatures.ctype(c_type) in (ctypes.c_int64, ctypes.c_void_p)
    with pytest.raises(ValueError, match="no ctypes type"):
        signatures.ctype("int32_t")


def test_a_slip_in_the_table_or_the_source_is_caught(monkeypatch):
    """The check fails for a reordered table entry and for a C parameter whose type changed."""
    entry = signatures.KERNELS["gather_add_{S}"]
    swapped = (entry[0], (entry[1][0], entry[1][1], entry[1][2], entry[1][4], entry[1][3], entry[1][5]))
    monkeypatch.setitem(signatures.KERNELS, "gather_add_{S}", swapped)
    with pytest.raises(AssertionError):
        test_the_table_matches_the_c_definitions()
    monkeypatch.setitem(signatures.KERNELS, "gather_add_{S}", entry)
    original = native.SOURCES[1].read_text()
    assert "int64_t k, int64_t exclude_self,\n                   const double *gram" in original

    class Edited:
        def read_text(self):
            return original.replace("int64_t k, int64_t exclude_self,\n                   const double *gram",
                                    "int64_t k, int exclude_self,\n                   const double *gram")

    monkeypatch.setattr(native, "SOURCES", (native.SOURCES[0], Edited()))
    with pytest.raises(AssertionError, match="knn_select_f64"):
        test_the_table_matches_the_c_definitions()


def test_calls_name_every_argument():
    if not native.available():
        pytest.skip("no C compiler: the native kernels are not built")
    kernel = native.kernel("gather_add", native.torch.float32)
    assert kernel.names == ("r0", "r1", "ch", "out", "source", "index")
    with pytest.raises(TypeError, match=r"missing \['index'\], unknown \['indices'\]"):
        kernel.arguments({"ch": 1, "out": 0, "source": 0, "indices": 0})
    assert kernel.arguments({"index": 3, "ch": 1, "source": 2, "out": 0}) == (1, 0, 2, 3)
