import collections
import pickle

import numpy as np
import pytest
from hostile_files import PAYLOAD_NAMES, hostile_object, python2_pickle, refused_global

from hspose import safe_pickle
from hspose.safe_pickle import UnsafePickleError


def plain_data():
    return {
        "floats": np.arange(12, dtype=np.float32).reshape(3, 4),
        "fortran": np.asfortranarray(np.arange(6.0).reshape(2, 3)),
        "ints": np.array([1, -2, 3], dtype=np.int64),
        "bools": np.array([True, False]),
        "strings": np.array(["mug", "can"]),
        "objects": np.array([1, "x", None], dtype=object),
        "record": np.zeros(2, dtype=[("x", "f4"), ("y", "i8")]),
        "empty": np.zeros((0, 4, 4)),
        "scalars": [np.float32(1.5), np.int64(-3), np.bool_(True), np.float64(2.25), np.uint8(7)],
        "dtype": np.dtype("<f8"),
        "python": [1, 2.5, "text", b"bytes", None, True, 1 + 2j, (1, 2), {3, 4}, frozenset([5]), bytearray(b"ab")],
        "ordered": collections.OrderedDict(b=1, a=2),
    }


def assert_same(a, b, where="value"):
    assert type(a) is type(b), f"{where}: {type(a)} vs {type(b)}"
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape, where
        assert a.flags.f_contiguous == b.flags.f_contiguous, where
        assert np.array_equal(a, b) if a.dtype != object else list(a) == list(b), where
    elif isinstance(a, dict):
        assert list(a) == list(b), where
        for key in a:
            assert_same(a[key], b[key], f"{where}[{key!r}]")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


@pytest.mark.parametrize("protocol", range(pickle.HIGHEST_PROTOCOL + 1))
def test_numpy_and_builtin_data_round_trip_at_every_protocol(protocol):
    data = plain_data()
    assert_same(safe_pickle.loads(pickle.dumps(data, protocol=protocol)), data)


def test_python2_pickles_load_with_latin1():
    label = {"class_ids": np.array([1, 6], dtype=np.int32), "rotations": np.eye(3, dtype=np.float32)[None].repeat(2, 0),
             "model_list": ["bottle_red_stanford_norm", "mug_brown_starbucks_norm"], "name": "caf\u00e9",
             "handle": {"scene_1_res": np.array([1.0, 0.0])}}
    raw = python2_pickle(label)
    assert b"cnumpy.core.multiarray\n_reconstruct" in raw and pickle.SHORT_BINSTRING in raw
    expected = pickle.loads(raw, encoding="latin1")  # the stdlib reading of the same bytes
    ours = safe_pickle.loads(raw, encoding="latin1")
    assert_same(ours, expected)
    assert ours["name"] == "caf\u00e9" and np.array_equal(ours["rotations"], label["rotations"])


def test_python3_protocol_2_bytes_use_codecs_encode_and_load():
    data = {"raw": b"\x00\xff latin", "array": np.arange(4, dtype=np.uint16)}
    raw = pickle.dumps(data, protocol=2)
    assert b"_codecs" in raw
    assert_same(safe_pickle.loads(raw), data)


@pytest.mark.parametrize("name", PAYLOAD_NAMES)
@pytest.mark.parametrize("protocol", [0, 2, pickle.HIGHEST_PROTOCOL])
def test_code_running_globals_are_refused_and_never_run(tmp_path, name, protocol):
    marker = tmp_path / "ran"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"rotations": np.eye(3), "x": [hostile_object(marker, name)]}, protocol=protocol))
    with pytest.raises(UnsafePickleError) as caught:
        safe_pickle.load_path(path, encoding="latin1")
    message = str(caught.value)
    assert str(path) in message and refused_global(marker, name) in message
    assert caught.value.global_name == refused_global(marker, name) and isinstance(caught.value, ValueError)
    assert not marker.exists()


class _Array(np.ndarray):
    pass


@pytest.mark.parametrize("case", ["subclass", "reconstructor", "getattr", "hidden-object", "object-scalar",
                                  "frombuffer-object", "state-twice", "codec", "persistent"])
def test_data_globals_cannot_be_bent_into_other_objects(case):
    if case == "subclass":  # a subclass is a global of its own; _reconstruct builds a plain ndarray only
        with pytest.raises(UnsafePickleError, match="_Array"):
            safe_pickle.loads(pickle.dumps(np.zeros(2).view(_Array), protocol=2))
        raw = b"cnumpy.core.multiarray\n_reconstruct\n(c__builtin__\nset\n(I0\ntS'b'\ntR."
        refused = "numpy _reconstruct"
    elif case == "reconstructor":
        raw, refused = b"ccopyreg\n_reconstructor\n(c__builtin__\nobject\nc__builtin__\nobject\nNtR.", "copyreg"
    elif case == "getattr":
        raw, refused = b"c__builtin__\ngetattr\n(c__builtin__\nset\nS'add'\ntR.", "builtins.getattr"
    elif case == "hidden-object":  # dtype state whose flags hide the objects: raw bytes read as pointers
        raw = pickle.dumps(np.float64(1.0), protocol=0).replace(b"(Vf8\n", b"(VO8\n")
        assert b"VO8" in raw
        refused = "numpy dtype .*inconsistent state"
    elif case == "object-scalar":  # numpy's scalar() of an object dtype returns the object itself
        raw = pickle.dumps(np.float64(1.0), protocol=0).replace(b"(Vf8\n", b"(VO8\n")
        raw = raw.replace(b"I-1\nI-1\nI0\nt", b"I-1\nI-1\nI63\nt")
        assert b"I63" in raw
        refused = "numpy scalar"
    elif case == "frombuffer-object":  # the same hidden-object dtype through protocol 5's _frombuffer
        raw = pickle.dumps(np.zeros(1), protocol=5).replace(b"\x94\x8c\x02f8\x94", b"\x94\x8c\x02O8\x94")
        assert b"O8" in raw
        refused = "numpy dtype"
    elif case == "state-twice":  # a second BUILD on a dtype already used by an array
        raw = (b"cnumpy\ndtype\n(VV8\nI00\nI01\ntRp0\n(I3\nV|\nNNNI8\nI1\nI0\ntb"
               b"g0\n(I3\nV|\nNNNI64\nI1\nI0\ntb.")
        refused = "state set twice"
    elif case == "codec":  # only latin-1: another codec is a lookup by name
        raw, refused = b"c_codecs\nencode\n(Vabc\nVrot13\ntR.", "_codecs.encode"
    else:
        raw, refused = b"Pid\n.", "persistent id"
    with pytest.raises(UnsafePickleError, match=refused):
        safe_pickle.loads(raw, source="case.pkl")


def test_damaged_pickles_keep_the_usual_errors():
    raw = pickle.dumps({"a": np.arange(3)}, protocol=2)
    with pytest.raises((EOFError, pickle.UnpicklingError)):
        safe_pickle.loads(raw[: len(raw) // 2])
    with pytest.raises(pickle.UnpicklingError):
        safe_pickle.loads(b"\x80\x02garbage")


def test_the_allowed_table_is_data_only():
    names = {f"{module}.{name}" for module, name in safe_pickle.allowed_globals()}
    assert not any(word in name for name in names for word in ("eval", "exec", "system", "Popen", "getattr",
                                                                "import", "open", "load", "apply"))
    assert "numpy.ndarray" in names and "numpy._core.multiarray._reconstruct" in names
