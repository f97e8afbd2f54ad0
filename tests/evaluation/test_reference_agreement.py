"""compute_nocs_map reproduces the reference NOCS code on the stored vectors (tolerances in docs/parity.md)."""

import json
import re

import numpy as np
import pytest
from nocs_cases import VECTORS, config_kwargs, load_case

from hspose.evaluation import compute_nocs_map, nocs_iou, pose_errors
from hspose.evaluation.metrics import SUMMARY_KEYS

CASES = ("clean", "noisy")
CONFIGS = ("hspose", "nocs")
SUMMARY = json.loads((VECTORS / "summary.json").read_text())


@pytest.fixture(scope="module")
def computed():
    out = {}
    for case in CASES:
        frames, data = load_case(case)
        for cfg in CONFIGS:
            out[case, cfg] = (compute_nocs_map(frames, **config_kwargs(data, cfg)), data)
    return out


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("cfg", CONFIGS)
def test_ap_arrays_match_reference(computed, case, cfg):
    metrics, data = computed[case, cfg]
    ref_iou, ref_pose = data[f"{cfg}__iou_aps"][1:], data[f"{cfg}__pose_aps"][1:]
    assert metrics.iou_ap.shape == ref_iou.shape and metrics.pose_ap.shape == ref_pose.shape
    assert np.isclose(metrics.iou_ap, ref_iou, rtol=0, atol=1e-6, equal_nan=True).all()
    assert np.isclose(metrics.pose_ap, ref_pose, rtol=0, atol=1e-6, equal_nan=True).all()
    assert metrics.degree_thresholds[-1] == 360 and metrics.shift_thresholds[-1] == 100


def _lookup(metrics, name: str, row: str) -> float:
    if m := re.fullmatch(r"IoU(\d+)", name):
        return metrics.iou_ap_at(int(m[1]) / 100, row)
    if m := re.fullmatch(r"(\d+)deg(\d+)cm", name):
        return metrics.pose_ap_at(float(m[1]), float(m[2]), row)
    if m := re.fullmatch(r"(\d+)deg", name):
        return metrics.pose_ap_at(float(m[1]), None, row)
    if m := re.fullmatch(r"(\d+)cm", name):
        return metrics.pose_ap_at(None, float(m[1]), row)
    raise AssertionError(name)


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("cfg", CONFIGS)
def test_reported_numbers_match_summary_json(computed, case, cfg):
    metrics, _ = computed[case, cfg]
    ref = SUMMARY["cases"][case]["results"][cfg]
    ours = metrics.summary()
    checked = 0
    for row, values in ref["raw"].items():
        for name, value in values.items():
            mine = 100 * _lookup(metrics, name, row)
            assert mine == pytest.approx(value, abs=1e-4), (row, name)
            assert f"{mine:.1f}" == ref["formatted"][row][name], (row, name)
            our_name = name.replace("deg", "°")
            if our_name in SUMMARY_KEYS:
                assert 100 * ours[row][our_name] == pytest.approx(value, abs=1e-4)
                checked += 1
    assert checked > 0


@pytest.mark.parametrize("case", CASES)
def test_pair_diagnostics_match_reference(case):
    _, data = load_case(case)
    made = data["pred_source_gt"] >= 0
    p, g = np.flatnonzero(made), data["pred_source_gt"][made]
    cls = data["gt_class_ids"][g] - 1
    vis = np.where(cls == 5, data["gt_handle_visibility"][g], 1)
    same = data["pred_class_ids"][p] == data["gt_class_ids"][g]
    symmetric = same & (np.isin(cls, [0, 1, 3]) | ((cls == 5) & (vis == 0)))
    iou = nocs_iou(
        data["pred_RTs"][p], data["pred_scales"][p], data["gt_RTs"][g], data["gt_scales"][g], symmetric
    )
    rot, shift = pose_errors(data["pred_RTs"][p], data["gt_RTs"][g], cls, vis)
    assert np.allclose(iou.astype(np.float32), data["pair_iou"][p], rtol=0, atol=1e-6, equal_nan=True)
    assert np.allclose(rot, data["pair_rot_err_deg"][p], rtol=0, atol=1e-8, equal_nan=True)
    assert np.allclose(shift, data["pair_shift_err_cm"][p], rtol=0, atol=1e-8)


def test_box_iou_runs_on_reference_and_differs_from_legacy():
    frames, data = load_case("noisy")
    box = compute_nocs_map(frames, **config_kwargs(data, "hspose"), iou="box")
    legacy = compute_nocs_map(frames, **config_kwargs(data, "hspose"))
    assert box.iou == "box" and box.iou_ap.shape == legacy.iou_ap.shape
    finite = np.isfinite(box.iou_ap)
    assert ((box.iou_ap[finite] >= 0) & (box.iou_ap[finite] <= 1)).all()
    assert not np.allclose(box.iou_ap, legacy.iou_ap, equal_nan=True)
