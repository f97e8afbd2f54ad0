"""Every official PoseNet_only loss term of the HS-Pose configurations, from the recorded outputs."""

import numpy as np
import pytest
import torch

from hspose.losses import OFFICIAL_LOSS_NAMES, TERM_NAMES, HSPoseCriterion
from hspose.structures import AuxOutput, PoseOutput, PoseSample

from parity_data import CASES, load_case

HS_CONFIGS = ("hspose_k10", "hspose_k20")
# the weighted 3x3 least-squares plane fit of the official code is ill-conditioned in float32
VOTE_TERMS = {"recon_point_vote", "recon_point_r", "recon_point_t", "recon_point_s", "recon_point_self"}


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
        atol = 5e-3 if official in VOTE_TERMS else 1e-4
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
        atol = 5e-3 if official in VOTE_TERMS else 1e-4
        assert abs(float(terms[ours]) - float(data[f"loss__{official}"])) <= atol, official
