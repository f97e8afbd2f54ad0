"""The native-kernel loader: cached builds, and a clean fall-back when no build is possible."""

import hashlib
import os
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


def _pooled_max(seed: int = 0):
    """A gather-max large enough to run on the pool at 2 threads: (inputs, result)."""
    from hspose.ops.sparse_max import gather_max

    g = torch.Generator().manual_seed(seed)
    features = torch.randn(2, 1000, 32, generator=g)
    idx = torch.randint(0, 1000, (2, 1000, 10), generator=g)
    return (features, idx), gather_max(features, idx)


def _forked_child(connection) -> None:
    from hspose.ops.native import pool

    torch.set_num_threads(2)
    (features, idx), result = _pooled_max()
    digest = hashlib.sha256(result.numpy().tobytes()).hexdigest()  # small: a pipe holds only ~64 KB
    connection.send((digest, pool._owner_pid == os.getpid()))
    connection.close()


def test_a_forked_child_builds_its_own_pool():
    """The parent's pool threads do not exist in a child: the child must not wait on them."""
    if not native.available():
        pytest.skip("no native build here")
    import multiprocessing

    from hspose.ops.native import pool

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        _, expected = _pooled_max()
        assert pool._executor is not None  # the parent's pool exists, with its threads
        context = multiprocessing.get_context("fork")
        receiver, sender = context.Pipe(duplex=False)
        child = context.Process(target=_forked_child, args=(sender,))
        child.start()
        sender.close()
        ready = receiver.poll(120)  # a child stuck on the parent's pool never answers
        answer = receiver.recv() if ready else None
        if not ready:
            child.kill()
        child.join()
        assert ready and child.exitcode == 0
        result, own_pool = answer
        assert own_pool and result == hashlib.sha256(expected.numpy().tobytes()).hexdigest()
    finally:
        torch.set_num_threads(before)


def test_the_pool_is_never_replaced_under_a_caller():
    """A caller holding the pool can still submit after another call ran at a larger thread count."""
    if not native.available():
        pytest.skip("no native build here")
    import threading

    from hspose.ops.native import pool

    before = torch.get_num_threads()
    (features, idx), expected = _pooled_max()
    try:
        torch.set_num_threads(2)
        held = pool.executor()
        results, failures = [], []

        def worker():
            try:
                for _ in range(5):
                    results.append(_pooled_max()[1])
            except Exception as error:  # reported below, with the main thread's outcome
                failures.append(error)

        thread = threading.Thread(target=worker)
        thread.start()
        for threads in (3, 1, 4, 2):
            torch.set_num_threads(threads)
            results.append(_pooled_max()[1])
        thread.join()
        assert not failures
        assert held.submit(int, "7").result() == 7  # still open for work
        assert pool.executor() is held
        assert len(results) == 9 and all(torch.equal(r, expected) for r in results)
    finally:
        torch.set_num_threads(before)
