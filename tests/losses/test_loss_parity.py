"""Every official PoseNet_only loss term of the HS-Pose configurations, from the recorded outputs."""

import numpy as np
import pytest
import torch

from hspose.losses import OFFICIAL_LOSS_NAMES, TERM_NAMES, HSPoseCriterion
from hspose.structures import AuxOutput, PoseOutput, PoseSample

from parity_data import CASES, load_case

HS_CONFIGS = ("hspose_k10", "hspose_k20")
# The weighted 3x3 least-squares plane fit of the official code is ill-conditioned in float32, so
# the box-voting terms differ more than the others. The largest differences over the four cases
# (float32 and float64 alike) were 4.4e-5 (vote), 3.7e-5 (r), 1.6e-4 (t), 3.8e-4 (s) and 1.2e-4
# (self); each tolerance is 3 times that, rounded up.
VOTE_TOLERANCE = {"recon_point_vote": 1.4e-4, "recon_point_r": 1.2e-4, "recon_point_t": 5e-4,
                  "recon_point_s": 1.2e-3, "recon_point_self": 4e-4}


def _case_inputs(data):
    t = {k: torch.from_numpy(v) for k, v in data.items() if v.dtype.kind != "U"}
    output = PoseOutput(
        t["axis_y"],
        t["axis_x"],
        t["conf_y"],
        t["conf_x"],
        t["translation"],
        t["size_residual"],
        t["size"],
        t["rotation"],
        AuxOutput(t["recon"], t["face_normal"], t["face_dis"], t["face_f"]),
    )
    batch = t["points"].shape[0]
    target = PoseSample(
        t["points"],
        t["category"],
        t["gt_R"],
        t["gt_t"],
        t["gt_size"],
        t["mean_shape"],
        t["sym"],
        torch.zeros(batch, 0, 3),
    )
    return output, target


def test_mapping_covers_every_official_term():
    data = load_case("hspose_k10", "box_b4")
    official = {str(name).split("/")[1] for name in data["loss_names"]}
    assert set(OFFICIAL_LOSS_NAMES) == official
    assert sorted(OFFICIAL_LOSS_NAMES.values()) == sorted(TERM_NAMES)
    assert len(set(TERM_NAMES)) == len(TERM_NAMES)


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("config", HS_CONFIGS)
def test_every_term_matches_official(config, case):
    data = load_case(config, case)
    output, target = _case_inputs(data)
    terms = HSPoseCriterion(official_plane_offset=True)(output, target)
    assert list(terms) == list(TERM_NAMES)
    errors = {}
    for official, ours in OFFICIAL_LOSS_NAMES.items():
        reference = float(data[f"loss__{official}"])
        if official == "Prop_sym_rt":
            reference = float(data["loss_crossdim_last__Prop_sym_rt"])  # per-sample cross product
        errors[official] = abs(float(terms[ours]) - reference)
        atol = VOTE_TOLERANCE.get(official, 1e-4)
        assert errors[official] <= atol, (official, float(terms[ours]), reference)
    total = float(sum(terms.values()))
    np.testing.assert_allclose(total, float(data["loss_crossdim_last__total"]), rtol=1e-4)
    if data["points"].shape[0] != 3:  # the official batch-dim cross product only differs at B = 3
        np.testing.assert_allclose(total, float(data["loss__total"]), rtol=1e-4)


def test_parity_in_float64_too():
    """The float64 evaluation agrees as well: nothing relies on float32 rounding."""
    data = load_case("hspose_k20", "mixed_b6")
    output, target = _case_inputs(data)
    to64 = lambda x: x.double() if torch.is_floating_point(x) else x  # noqa: E731
    output = PoseOutput(*[to64(v) for v in output[:-1]], AuxOutput(*[to64(v) for v in output.aux]))
    target = PoseSample(*[to64(v) for v in target])
    terms = HSPoseCriterion(official_plane_offset=True)(output, target)
    for official, ours in OFFICIAL_LOSS_NAMES.items():
        atol = VOTE_TOLERANCE.get(official, 1e-4)
        assert abs(float(terms[ours]) - float(data[f"loss__{official}"])) <= atol, official
