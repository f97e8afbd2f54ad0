import dataclasses

import pytest
import torch

from hspose import HSPose, HSPoseConfig
from hspose.model.hspose import PRESETS


def cloud(b=2, n=1028, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, n, 3, generator=g) * torch.tensor([0.05, 0.1, 0.05]) + torch.tensor([0.0, 0.0, 0.8])


def test_parameter_counts_match_official():
    assert sum(p.numel() for p in HSPose(HSPoseConfig.preset("D0")).parameters()) == 9_709_871
    assert sum(p.numel() for p in HSPose(HSPoseConfig.preset("A0")).parameters()) == 8_611_759
    model = HSPose()
    assert sum(p.numel() for p in model.encoder.parameters()) == 3_101_568
    assert model.config.feature_channels == 1286


@pytest.mark.parametrize("preset", list(PRESETS))
def test_every_parameter_gets_a_gradient(preset):
    # small channels keep this fast; the wiring is the same as the full model
    config = HSPoseConfig.preset(preset, encoder_channels=(8, 8, 16, 16, 16), head_hidden=(16, 8, 8))
    model = HSPose(config).train()
    # batch 4: with 2 samples the BatchNorm after the point max passes (almost) no gradient back
    out = model(cloud(4, 256), torch.tensor([0, 2, 4, 5]), generator=torch.Generator().manual_seed(0))
    loss = sum(t.float().square().mean() for t in out[:-1] if t is not None)
    loss = loss + sum(t.square().mean() for t in out.aux)
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing
    # a bias right before a BatchNorm has an analytically zero gradient in training mode
    before_bn = {f"{h}.conv{i}.bias" for h in ("rot_y_head", "rot_x_head", "ts_head") for i in (1, 2, 3)}
    before_bn |= {f"point_mlp.linears.{i}.bias" for i in range(3)} | {"recon_head.mlp.linears.0.bias"}
    before_bn |= {f"box_face_head.mlp.linears.{i}.bias" for i in range(3)}
    zero = [n for n, p in model.named_parameters() if n not in before_bn and p.grad.abs().sum() == 0]
    assert not zero


def test_training_branch_widths_are_configurable_and_default_to_the_official():
    default = HSPose(HSPoseConfig.preset("D0", encoder_channels=(8, 8, 16, 16, 16), head_hidden=(16, 8, 8)))
    assert [lin.out_features for lin in default.point_mlp.linears] == [512, 512, 256]
    assert default.recon_head.mlp.linears[0].out_features == 128
    assert [lin.out_features for lin in default.box_face_head.mlp.linears] == [512, 256, 128]
    config = HSPoseConfig.preset("D0", encoder_channels=(8, 8, 16, 16, 16), head_hidden=(16, 8, 8),
                                 reconstruction_hidden=(24, 20, 12), box_face_hidden=(14, 10, 6))
    model = HSPose(config).train()
    assert [lin.out_features for lin in model.point_mlp.linears] == [24, 20, 12]
    assert model.recon_head.mlp.linears[0].in_features == 12 and model.recon_head.mlp.linears[0].out_features == 6
    assert [lin.out_features for lin in model.box_face_head.mlp.linears] == [14, 10, 6]
    # the head-only parameters are unchanged by the training-branch widths
    branches = ("point_mlp", "recon_head", "box_face_head")
    heads = {n: p.shape for n, p in default.named_parameters() if not n.startswith(branches)}
    assert heads == {n: p.shape for n, p in model.named_parameters() if not n.startswith(branches)}
    out = model(cloud(4, 256), torch.tensor([0, 2, 4, 5]), generator=torch.Generator().manual_seed(0))
    assert out.aux.recon.shape == (4, 256, 3) and out.aux.face_normal.shape == (4, 256, 6, 3)
    assert out.aux.face_distance.shape == out.aux.face_confidence.shape == (4, 256, 6)
    sum(t.square().mean() for t in out.aux).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for n, p in model.named_parameters()
               if n.startswith(branches))


@pytest.mark.parametrize("batch", [1, 3])
def test_output_shapes_and_properties(batch):
    model = HSPose(HSPoseConfig.preset("E0")).eval()
    with torch.no_grad():
        out = model(cloud(batch), torch.arange(batch), generator=torch.Generator().manual_seed(1))
    assert out.rotation.shape == (batch, 3, 3) and out.aux is None
    eye = torch.eye(3).expand(batch, 3, 3)
    torch.testing.assert_close(out.rotation.transpose(1, 2) @ out.rotation, eye, atol=1e-5, rtol=0)
    assert torch.allclose(torch.linalg.det(out.rotation), torch.ones(batch), atol=1e-5)
    assert ((out.conf_y > 0) & (out.conf_y < 1)).all()
    assert torch.allclose(out.axis_y.norm(dim=-1), torch.ones(batch), atol=1e-5)
    torch.testing.assert_close(out.size, out.size_residual + model.mean_size[torch.arange(batch)])


def test_return_aux_in_eval_and_same_parameters_in_both_modes():
    model = HSPose()
    keys_train = set(model.train().state_dict())
    keys_eval = set(model.eval().state_dict())
    assert keys_train == keys_eval
    with torch.no_grad():
        out = model(cloud(2), torch.tensor([1, 2]), generator=torch.Generator().manual_seed(0), return_aux=True)
    assert out.aux.recon.shape == (2, 1028, 3) and out.aux.face_normal.shape == (2, 1028, 6, 3)
    assert out.aux.face_distance.shape == (2, 1028, 6) and out.aux.face_confidence.shape == (2, 1028, 6)


def test_seeded_pooling_is_reproducible_and_symmetric_keeps_y():
    model = HSPose().eval()
    x = cloud(2)
    with torch.no_grad():
        a = model(x, torch.tensor([0, 3]), generator=torch.Generator().manual_seed(5))
        b = model(x, torch.tensor([0, 3]), generator=torch.Generator().manual_seed(5))
    assert torch.equal(a.rotation, b.rotation)
    # bottle and can are y-symmetric: R's y column is exactly the normalised predicted y axis
    torch.testing.assert_close(a.rotation[..., 1], torch.nn.functional.normalize(a.axis_y, dim=-1))


def test_factorised_heads_equal_full_resolution_product():
    model = HSPose().eval()
    x, c = cloud(2), torch.tensor([4, 5])
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        out = model(x, c, generator=g)
        feat = model.point_features(x, c, generator=torch.Generator().manual_seed(3))
        ts_input = torch.cat([feat, x - x.mean(1, keepdim=True)], -1)
        rot_y = model.rot_y_head(feat)
        ts = model.ts_head(ts_input)
    torch.testing.assert_close(out.conf_y, torch.sigmoid(rot_y[:, 0]), atol=1e-5, rtol=0)
    torch.testing.assert_close(out.size_residual, ts[:, 3:6], atol=1e-5, rtol=0)


@pytest.mark.parametrize("preset,tol", [("A0", 1e-4), ("D0", 5e-3)])
def test_translation_equivariance_of_the_translation_output(preset, tol):
    # the encoder sees the centred cloud, so shifting the input shifts t by the same vector; with
    # RF-F (D0) float rounding of the centred cloud can flip near-tied feature neighbours
    model = HSPose(HSPoseConfig.preset(preset)).eval()
    x, c, shift = cloud(1), torch.tensor([2]), torch.tensor([0.1, -0.2, 0.3])
    with torch.no_grad():
        a = model(x, c, generator=torch.Generator().manual_seed(0))
        b = model(x + shift, c, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(b.translation, a.translation + shift, atol=tol, rtol=0)
    torch.testing.assert_close(b.rotation, a.rotation, atol=tol, rtol=0)


def test_neighbour_study_config_and_presets():
    config = HSPoseConfig.preset("D0", num_neighbors=30, context_neighbors=5)
    model = HSPose(config)
    assert model.encoder.neighbor_counts(1028) == ([30, 30, 8], [5, 5, 5])
    assert HSPoseConfig.preset("e0").num_neighbors == 20
    assert HSPoseConfig.from_dict(dataclasses.asdict(config)) == config
    with pytest.raises(ValueError, match="unknown preset"):
        HSPoseConfig.preset("F9")
    with pytest.raises(ValueError, match="unknown HSPoseConfig keys"):
        HSPoseConfig.from_dict({"neighbours": 3})


@pytest.mark.parametrize("points,category,match", [
    (torch.randn(2, 1028), torch.tensor([0, 1]), r"\(B, N, 3\)"),
    (torch.randn(2, 1028, 3), torch.tensor([0]), "batch"),
    (torch.randn(2, 1028, 3), torch.tensor([0.0, 1.0]), "int64"),
    (torch.randn(2, 1028, 3), torch.tensor([0, 6]), "0..5"),
    (torch.randn(2, 40, 3), torch.tensor([0, 1]), "at least"),
    (torch.full((1, 1028, 3), float("nan")), torch.tensor([0]), "NaN"),
    (torch.randint(0, 5, (1, 1028, 3)), torch.tensor([0]), "floating"),
])
def test_bad_input(points, category, match):
    with pytest.raises(ValueError, match=match):
        HSPose().eval()(points, category)


def test_training_needs_batch_of_two():
    with pytest.raises(ValueError, match="at least 2"):
        HSPose().train()(cloud(1), torch.tensor([0]))


def test_injected_indices_are_checked():
    with pytest.raises(ValueError, match="pool1_keep"):
        HSPose().eval()(cloud(1), torch.tensor([0]), neighbors={"pool1_keep": torch.arange(10)})


def test_state_dict_keys_snapshot():
    keys = list(HSPose().state_dict())
    assert len(keys) == 160
    assert keys[:3] == ["encoder.conv0.graph_conv.directions", "encoder.conv0.ste.weight",
                        "encoder.conv0.context.linear.weight"]
    assert "encoder.conv4.graph_conv.weights" in keys and "box_face_head.out.weight" in keys
