"""The network equals the official HS-Pose / GPV-Pose network on the recorded parity cases."""

import pytest
import torch

from hspose import HSPose, HSPoseConfig
from hspose.model.convert import convert_official_state_dict
from hspose.model.neighborhoods import Neighborhoods

from official_weights import make_official_state_dict
from parity_data import PRESET_OF_CONFIG, all_cases, load_case, recorded_neighbors

OUTPUTS = ["axis_y", "axis_x", "conf_y", "conf_x", "translation", "size_residual", "size", "rotation"]
AUX = {"recon": "recon", "face_normal": "face_normal", "face_dis": "face_distance", "face_f": "face_confidence"}
# The "free" run (hspose's own kNN, seeded pooling) against the official outputs: near-tied
# feature-space neighbours flip, and a flipped neighbour moves an object's output. The largest
# differences over the six cases were 8.3e-3 (axes, confidences, rotation: hspose_k20 box_b4) and
# 4.9e-2 (translation, size: hspose_k20 mixed_b6, one object); each tolerance is that times 2,
# rounded up (the margin for another CPU's rounding flipping other near ties).
FREE_TOLERANCE = {"axis_y": 2e-2, "axis_x": 2e-2, "conf_y": 2e-2, "conf_x": 2e-2, "rotation": 2e-2,
                  "translation": 1e-1, "size_residual": 1e-1, "size": 1e-1}
# The feature-space (RF-F) neighbour sets of the free run against the recorded official ones:
# on average over the points of every layer of every case at least this share is the same (the
# lowest seen was 99.5 %: hspose_k20 mixed_b6 conv4_rff), and every point keeps at least half of
# its neighbours (the lowest seen: 6 of 8).
FREE_NEIGHBOUR_SHARE = 0.99
FREE_NEIGHBOUR_SHARE_PER_POINT = 0.5


def build(config, data):
    model = HSPose(HSPoseConfig.preset(PRESET_OF_CONFIG[config])).eval()
    model.load_state_dict(convert_official_state_dict(make_official_state_dict(config, int(data["weights_seed"]))))
    return model


@pytest.fixture(scope="module", params=all_cases(), ids=lambda p: f"{p[0]}-{p[1]}")
def case(request):
    config, name = request.param
    data = load_case(config, name)
    return config, data, build(config, data)


def test_tight_parity_with_recorded_indices(case):
    config, data, model = case
    points, category = torch.from_numpy(data["points"]), torch.from_numpy(data["category"])
    neighbors = recorded_neighbors(data)
    with torch.no_grad():
        out = model(points, category, return_aux=True, neighbors=neighbors)
    for name in OUTPUTS:
        torch.testing.assert_close(getattr(out, name), torch.from_numpy(data[name]), rtol=0, atol=1e-4,
                                   msg=lambda m, n=name: f"{config} {n}: {m}")
    for official, ours in AUX.items():
        torch.testing.assert_close(getattr(out.aux, ours), torch.from_numpy(data[official]), rtol=0, atol=1e-4,
                                   msg=lambda m, n=ours: f"{config} {n}: {m}")
    if "feat_head64" in data:
        with torch.no_grad():
            feat = model.point_features(points, category, neighbors=neighbors)
        assert feat.shape[-1] == 1286
        torch.testing.assert_close(feat[:, :64], torch.from_numpy(data["feat_head64"]), rtol=0, atol=2e-4)


def test_free_parity_with_own_knn_and_seeded_pooling(case, monkeypatch):
    config, data, model = case
    points, category = torch.from_numpy(data["points"]), torch.from_numpy(data["category"])
    generator = torch.Generator().manual_seed(int(data["pool_seed"]))
    searched = {}
    search = Neighborhoods.features

    def recording(self, tag, features, k):
        searched[tag] = search(self, tag, features, k)
        return searched[tag]

    monkeypatch.setattr(Neighborhoods, "features", recording)
    with torch.no_grad():
        out = model(points, category, generator=generator, return_aux=True)
    recorded = sorted(k[len("knn__"):] for k in data if k.startswith("knn__") and k.endswith("_rff"))
    assert sorted(searched) == recorded  # GPV-Pose has no feature-space search, HS-Pose one per RF-F layer
    for tag in recorded:
        ours, theirs = searched[tag], torch.from_numpy(data[f"knn__{tag}"])
        assert ours.shape == theirs.shape, tag
        share = (ours.unsqueeze(-1) == theirs.unsqueeze(-2)).any(-1).double().mean(-1)  # (B, M) per point
        assert share.mean() >= FREE_NEIGHBOUR_SHARE, f"{config} {tag}: {share.mean():.4f} of the neighbours shared"
        assert share.min() >= FREE_NEIGHBOUR_SHARE_PER_POINT, f"{config} {tag}: a point keeps {share.min():.2f}"
    for name in OUTPUTS:
        # GPV-Pose has only position kNN and is smooth: the tight tolerance holds without injection.
        tol = 1e-4 if config.startswith("gpv") else FREE_TOLERANCE[name]
        torch.testing.assert_close(getattr(out, name), torch.from_numpy(data[name]), rtol=0, atol=tol,
                                   msg=lambda m, n=name: f"{config} {n}: {m}")


def test_position_knn_matches_recorded_sets():
    data = load_case("hspose_k20", "mixed_b6")
    from hspose.ops.knn import knn_indices

    v = torch.from_numpy(data["points"])
    v = v - v.mean(1, keepdim=True)
    ours = knn_indices(v, 20).sort(-1).values
    assert torch.equal(ours, torch.from_numpy(data["knn__conv0_rfp"]).sort(-1).values)
