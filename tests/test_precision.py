"""hspose.precision: which products the bf16 context rewrites, which it leaves alone, the checks."""

import logging

import pytest
import torch
import torch.nn.functional as F
from torch.utils._python_dispatch import TorchDispatchMode

import hspose.precision as precision
from hspose.model.hspose import HSPose, HSPoseConfig
from hspose.ops.knn import knn_indices
from hspose.precision import PRECISIONS, check_precision, matrix_products, network_products, warn_if_emulated

SMALL = dict(encoder_channels=(16, 16, 32, 32, 32), head_hidden=(32, 16, 16))


def _operands(seed=0, dtype=torch.float32, outputs=24):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(64, 40, generator=g, dtype=dtype)
    w = torch.randn(outputs, 40, generator=g, dtype=dtype)
    b = torch.randn(outputs, generator=g, dtype=dtype)
    return x, w, b


def test_check_precision_names_the_choices():
    assert PRECISIONS == ("float32", "bf16")
    assert check_precision("bf16") == "bf16"
    with pytest.raises(ValueError, match=r"precision must be one of 'float32', 'bf16', got 'fp16'"):
        check_precision("fp16")
    with pytest.raises(ValueError, match="got 'bfloat16'"):
        matrix_products("bfloat16")


@pytest.mark.parametrize("call", ["linear", "linear_no_bias", "addmm"])
def test_float32_products_run_in_bfloat16_with_float32_results(call):
    x, w, b = _operands()
    product = {"linear": lambda: F.linear(x, w, b), "linear_no_bias": lambda: F.linear(x, w),
               "addmm": lambda: torch.addmm(b, x, w.T)}[call]
    bias = torch.zeros(24, dtype=torch.float64) if call == "linear_no_bias" else b.double()
    exact = x.double() @ w.double().T + bias
    with matrix_products("bf16"):
        out = product()
    float32 = product()  # outside the context: float32 again
    assert out.dtype == torch.float32 and float32.dtype == torch.float32
    # Inputs rounded to bfloat16, float32 accumulation, one bfloat16 rounding of the product,
    # the bias added in float32.
    rounded = x.bfloat16().double() @ w.bfloat16().double().T
    # bfloat16 keeps 8 significant bits: the product's rounding is at most 2^-8 of it (the float32
    # accumulation and bias addition add rounding of order 1e-7 of the values).
    assert ((out.double() - bias - rounded).abs() <= 2 ** -8 * rounded.abs() + 1e-5).all()
    error, float32_error = (out.double() - exact).abs().max(), (float32.double() - exact).abs().max()
    assert 100 * float32_error < error < 0.1  # bfloat16's error, far above float32's, and not garbage
    if call == "linear_no_bias":  # every value a bfloat16 number, which float32 products rarely are
        assert torch.equal(out.bfloat16().float(), out)
        assert not torch.equal(float32.bfloat16().float(), float32)


def test_other_products_and_dtypes_are_left_alone():
    x, w, b = _operands(dtype=torch.float64)
    f32 = [t.float() for t in (x, w, b)]
    cases = {
        "float64 linear": lambda: F.linear(x, w, b),
        "float64 addmm": lambda: torch.addmm(b, x, w.T),
        "float64 bmm (the neighbour search's products)": lambda: torch.bmm(x[None], w.T[None]),
        "float32 @ (the rotation assembly's products)": lambda: f32[0] @ f32[1].T,
        "float32 bmm": lambda: torch.bmm(f32[0][None], f32[1].T[None]),
        "addmm with beta": lambda: torch.addmm(f32[2], f32[0], f32[1].T, beta=0.5),
    }
    for name, call in cases.items():
        expected = call()
        with matrix_products("bf16"):
            got = call()
        assert got.dtype == expected.dtype and torch.equal(got, expected), name


@pytest.mark.parametrize("narrow", ["inputs", "outputs"])
def test_narrow_products_stay_float32(narrow):
    """Layers on xyz (3 inputs) and the heads' output layers (4 or 6 outputs: the pose itself) are
    not rounded to bfloat16; one column wider, they are."""
    def operands(columns):
        g = torch.Generator().manual_seed(1)
        shape = (24, columns) if narrow == "inputs" else (columns, 24)
        w = torch.randn(shape, generator=g)
        return torch.randn(64, shape[1], generator=g), w, torch.randn(shape[0], generator=g)

    narrow_set, wide_set = operands(precision.NARROW - 1), operands(precision.NARROW)
    for call in (lambda x, w, b: F.linear(x, w, b), lambda x, w, b: torch.addmm(b, x, w.T)):
        with matrix_products("bf16"):
            kept, reduced = call(*narrow_set), call(*wide_set)
        assert torch.equal(kept, call(*narrow_set))
        assert not torch.equal(reduced, call(*wide_set))
    assert precision.NARROW <= min(HSPoseConfig().head_hidden + SMALL["head_hidden"] + SMALL["encoder_channels"])
    assert precision.NARROW > 6  # the widest output layer (translation + size residual)


def test_float32_precision_is_the_plain_code_path():
    x, w, b = _operands()
    with matrix_products("float32"):
        out = F.linear(x, w, b)
    assert torch.equal(out, F.linear(x, w, b))
    assert not isinstance(matrix_products("float32"), precision._Bfloat16Products)


def test_neighbour_search_unchanged_inside_the_context():
    """Position neighbours of float32 points are the same indices inside the bf16 context; a
    context that also put the batched products in bfloat16 (the search's) would change them."""
    g = torch.Generator().manual_seed(4)
    points = torch.rand(2, 300, 3, generator=g) * 0.2 - 0.1
    features = torch.randn(2, 300, 32, generator=g)
    expected = [knn_indices(points, 10), knn_indices(features, 10)]
    with matrix_products("bf16"):
        got = [knn_indices(points, 10), knn_indices(features, 10)]
    assert all(torch.equal(a, b) for a, b in zip(got, expected))
    with _BatchedProductsToo():
        planted = [knn_indices(features, 10)]
    assert not torch.equal(planted[0], expected[1])


class _BatchedProductsToo(precision._Bfloat16Products):
    """A planted bug: the batched products (the neighbour search's distances) in bfloat16 too."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        if func in (torch.bmm, torch.baddbmm, torch.Tensor.bmm):
            kwargs = kwargs or {}
            cast = [a.bfloat16() if isinstance(a, torch.Tensor) and a.is_floating_point() else a for a in args]
            return func(*cast, **kwargs).to(args[1].dtype)
        return super().__torch_function__(func, types, args, kwargs)


class _ProductLog(TorchDispatchMode):
    """FLOPs of linear / mm / addmm / bmm / baddbmm per dtype of the first operand."""

    def __init__(self):
        super().__init__()
        self.flops: dict[torch.dtype, int] = {}

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        packet = func.overloadpacket
        if packet in (torch.ops.aten.mm, torch.ops.aten.bmm):
            a, columns = args[0], args[1].shape[-1]
        elif packet in (torch.ops.aten.addmm, torch.ops.aten.baddbmm):
            a, columns = args[1], args[2].shape[-1]
        elif packet is torch.ops.aten.linear:  # reaches a dispatch mode whole, its product below it
            a, columns = args[0], args[1].shape[0]
        elif packet is torch.ops.aten.matmul:  # so does ``@`` (the rotation assembly's)
            a, columns = args[0], args[1].shape[-1]
        else:
            return out
        flops = 2 * a.numel() * columns
        self.flops[a.dtype] = self.flops.get(a.dtype, 0) + flops
        return out


def _small_network(preset="D0"):
    torch.manual_seed(0)
    model = HSPose(HSPoseConfig.preset(preset, **SMALL)).eval()
    points = torch.rand(2, 256, 3, generator=torch.Generator().manual_seed(1)) * 0.1 + torch.tensor([0, 0, 0.7])
    return model, points, torch.tensor([1, 5])


def _network_flops(context, preset="D0"):
    model, points, category = _small_network(preset)
    if callable(context):
        context = context(model)
    log = _ProductLog()
    with torch.inference_mode(), context, log:
        model(points, category, generator=torch.Generator().manual_seed(2))
    return log.flops


@pytest.mark.parametrize("preset", ["D0", "A0"])
def test_the_networks_learned_products_all_run_in_bfloat16(preset):
    """Every layer multiplies through linear/addmm: a layer that bypassed them would stay float32."""
    baseline = _network_flops(matrix_products("float32"), preset)
    reduced = _network_flops(matrix_products("bf16"), preset)
    assert torch.bfloat16 not in baseline and baseline[torch.float32] > 0
    # What stays float32 is the layers on xyz, the heads' output layers and the rotation
    # assembly's 3x3 products: there, and far below 1 %.
    assert 0 < reduced[torch.float32] < 0.01 * baseline[torch.float32]
    assert reduced[torch.bfloat16] + reduced[torch.float32] == baseline[torch.float32]
    # The feature-space neighbour search's float64 products (D0's RF-F; A0 searches positions only,
    # in the native kernel, which forms its distances itself).
    assert reduced.get(torch.float64, 0) == baseline.get(torch.float64, 0)
    assert (baseline.get(torch.float64, 0) > 0) == (preset == "D0")


def test_network_products_keep_the_encoder_float32():
    """network_products: the encoder's features (which pick the RF-F neighbours) bit for bit those
    of float32, the heads' products in bfloat16, and no hook left on the model afterwards."""
    model, points, category = _small_network("D0")
    with torch.inference_mode():
        expected = model.point_features(points, category, generator=torch.Generator().manual_seed(2))
        plain = model(points, category, generator=torch.Generator().manual_seed(2))
        with network_products("bf16", model):
            features = model.point_features(points, category, generator=torch.Generator().manual_seed(2))
            reduced = model(points, category, generator=torch.Generator().manual_seed(2))
        with matrix_products("bf16"):
            everything = model.point_features(points, category, generator=torch.Generator().manual_seed(2))
    assert torch.equal(features, expected)
    assert not torch.equal(everything, expected)  # the plain context would round the encoder too
    assert not torch.equal(reduced.rotation, plain.rotation)
    assert not model.encoder._forward_pre_hooks and not model.encoder._forward_hooks
    baseline = _network_flops(matrix_products("float32"))
    heads = _network_flops(lambda m: network_products("bf16", m))
    assert heads[torch.bfloat16] + heads[torch.float32] == baseline[torch.float32]
    # The heads: 46 % of this small network's products (75 % of full D0's).
    assert 0.3 * baseline[torch.float32] < heads[torch.bfloat16] < 0.7 * baseline[torch.float32]


def test_network_products_resume_after_an_error_in_the_encoder(monkeypatch):
    model, points, _ = _small_network("D0")
    x, w, b = _operands(outputs=precision.NARROW)
    float32 = F.linear(x, w, b)

    def failing(*args, **kwargs):
        raise RuntimeError("planted")

    monkeypatch.setattr(model.encoder, "forward", failing)
    with network_products("bf16", model):
        with pytest.raises(RuntimeError, match="planted"):
            model.encoder(points)
        after = F.linear(x, w, b)  # bfloat16 again once the encoder has been left, even by an error
    assert not torch.equal(after, float32)


def test_emulated_devices_warn_once(monkeypatch, caplog):
    monkeypatch.setattr(precision, "_warned", set())
    monkeypatch.setattr(precision, "bfloat16_flags", lambda: set())
    with caplog.at_level(logging.WARNING, logger="hspose.precision"):
        assert warn_if_emulated("cpu") is False
        assert warn_if_emulated("cpu") is False
    warnings = [r for r in caplog.records if r.name == "hspose.precision"]
    assert len(warnings) == 1 and "avx512_bf16" in warnings[0].getMessage()
    assert "slower than float32" in warnings[0].getMessage()
    caplog.clear()
    monkeypatch.setattr(precision, "_warned", set())
    monkeypatch.setattr(precision, "bfloat16_flags", lambda: {"avx512_bf16"})
    with caplog.at_level(logging.WARNING, logger="hspose.precision"):
        assert warn_if_emulated("cpu") is True
    assert not caplog.records


def test_bfloat16_flags_reads_this_cpu():
    flags = precision.bfloat16_flags()
    assert flags <= {"avx512_bf16", "amx_bf16", "bf16"}
    try:
        with open("/proc/cpuinfo") as f:
            listed = next((line for line in f if line.startswith(("flags", "Features"))), "")
    except OSError:
        pytest.skip("no /proc/cpuinfo")
    assert ("avx512_bf16" in listed.split()) == ("avx512_bf16" in flags)
