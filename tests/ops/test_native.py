"""The native-kernel loader: cached builds, and a clean fall-back when no build is possible."""

import warnings

import pytest
import torch

from hspose.ops import native


@pytest.fixture
def fresh(monkeypatch, tmp_path):
    """A loader with no build tried yet, caching under tmp_path."""
    monkeypatch.setenv("HSPOSE_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(native, "_library", None)
    monkeypatch.setattr(native, "_tried", False)
    return tmp_path


def test_a_failing_compiler_warns_once_and_falls_back(fresh, monkeypatch):
    monkeypatch.setenv("CC", "false")  # found on PATH, exits 1
    monkeypatch.setattr(native, "_compiler", lambda: "false")
    with pytest.warns(RuntimeWarning, match="native kernels unavailable"):
        assert not native.available()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert not native.supports(torch.zeros(1))  # no second warning, no second build
    assert not list((fresh / "native").glob("*.so")) and not list((fresh / "native").glob(".build-*"))


def test_switched_off_by_environment(fresh, monkeypatch):
    monkeypatch.setenv("HSPOSE_NATIVE", "0")
    assert not native.available()


def test_no_compiler_means_the_pytorch_path(fresh, monkeypatch):
    monkeypatch.setattr(native, "_compiler", lambda: None)
    assert not native.available()


def test_build_is_cached_and_reused(fresh):
    if native._compiler() is None:
        pytest.skip("no C compiler")
    assert native.available()
    (built,) = (fresh / "native").glob("kernels-*.so")
    stamp = built.stat().st_mtime_ns
    native._tried = False
    native._library = None
    assert native.available()
    assert built.stat().st_mtime_ns == stamp


def test_only_cpu_float_tensors_are_taken():
    if not native.available():
        pytest.skip("no C compiler")
    assert native.supports(torch.zeros(2), None, torch.zeros(2))
    assert not native.supports(torch.zeros(2, dtype=torch.bfloat16))
    assert not native.supports(torch.zeros(2), torch.zeros(2, dtype=torch.float64))


def test_disabled_switches_off_this_thread_only():
    if not native.available():
        pytest.skip("no native build here")
    import threading

    t = torch.zeros(3)
    assert native.supports(t)
    seen = []
    with native.disabled():
        assert not native.supports(t)
        with native.disabled():
            assert not native.supports(t)
        assert not native.supports(t)  # the outer block still holds
        worker = threading.Thread(target=lambda: seen.append(native.supports(t)))
        worker.start()
        worker.join()
    assert seen == [True] and native.supports(t)


def test_disabled_is_restored_after_an_error():
    if not native.available():
        pytest.skip("no native build here")
    with pytest.raises(KeyError), native.disabled():
        raise KeyError("x")
    assert native.supports(torch.zeros(3))
