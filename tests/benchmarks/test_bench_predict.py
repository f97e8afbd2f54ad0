"""bench_predict's projection to a 300 GFLOP/s CPU and speed_common's per-operator product timer."""

import sys

import pytest
import torch
import torch.nn.functional as F
from benchmark_scripts import BENCHMARKS, load_benchmark_script


@pytest.fixture(scope="module")
def bench_predict():
    sys.path.insert(0, str(BENCHMARKS))  # the script imports its sibling speed_common
    try:
        yield load_benchmark_script("bench_predict")
    finally:
        sys.path.remove(str(BENCHMARKS))


def test_projection_readings(bench_predict):
    assert bench_predict.TARGET_PEAK_GFLOPS == 300.0
    # A machine at a third of the target's peak: the products take a third of their time there.
    low, high = bench_predict.projected_ms(frame_ms=900.0, products_ms=600.0, peak_gflops=100.0)
    assert low == pytest.approx(600.0 / 3 + 300.0)  # the rest as here
    assert high == pytest.approx(900.0 / 3)  # everything scaled
    # At the target's own peak both readings are the frame itself.
    assert bench_predict.projected_ms(500.0, 200.0, 300.0) == pytest.approx((500.0, 500.0))


def test_product_seconds_splits_by_dtype(bench_predict):
    speed_common = sys.modules["speed_common"]
    x32, w32 = torch.randn(256, 128), torch.randn(64, 128)
    x64 = torch.randn(2, 256, 16, dtype=torch.float64)

    def call():
        F.linear(x32, w32)
        torch.addmm(torch.zeros(64), x32, w32.T)
        torch.bmm(x64, x64.transpose(1, 2))
        (x32 * 2).sum()  # not a product: not counted

    seconds = speed_common.product_seconds(call, torch.device("cpu"))
    assert set(seconds) == {torch.float32, torch.float64}
    assert all(value > 0 for value in seconds.values())
