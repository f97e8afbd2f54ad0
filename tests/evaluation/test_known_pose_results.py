"""Ground-truth poses written as result files and scored, then exact perturbations of them: the AP
tables must be exactly what the perturbation implies (see ``known_poses``)."""

import json

import numpy as np
import pytest
from known_poses import (
    SIZES,
    assert_iou_ap_step,
    assert_pose_ap,
    expected_pose_ap,
    ground_truth_frames,
    move,
    predictions,
    resize,
    turn,
)

from hspose.categories import CATEGORY_NAMES
from hspose.cli import main
from hspose.evaluation import compute_nocs_map, save_frame_result

BOTTLE, BOWL, CAMERA, CAN, LAPTOP, MUG = range(6)
MEAN = 6


@pytest.fixture(scope="module")
def truth():
    return ground_truth_frames()


def test_ground_truth_as_result_files_scores_100_everywhere(truth, tmp_path, capsys):
    results = tmp_path / "REAL275"
    for index, frame in enumerate(predictions(truth)):
        save_frame_result(results / f"results_test_scene_1_{index:04d}.pkl", frame)
    out = tmp_path / "report"
    assert main(["evaluate-results", str(results), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    payload = json.loads((out / "metrics.json").read_text())
    for iou in ("nocs", "box"):
        data = payload[iou]
        assert data["num_frames"] == 4 and sum(data["num_gt"].values()) == sum(data["num_pred"].values()) == 26
        for row, values in data["summary"].items():
            assert values and all(v == 1.0 for v in values.values()), (iou, row, values)
        iou_ap = np.array(data["iou_ap"])
        # IoU 1 between a box and itself never passes the strict threshold 1.0, every other one does
        assert (iou_ap[:, :-1] == 1).all() and (iou_ap[:, -1] == 0).all()
        pose_ap = np.array(data["pose_ap"])
        assert (pose_ap[:, 1:, :] == 1).all()  # the 0° row is the knife-edge (see known_poses)
    table_rows = [line for line in printed.splitlines() if line.startswith("| ") and "category" not in line]
    assert len(table_rows) == 7
    for line in table_rows:
        cells = [c.strip() for c in line.strip("|").split("|")[1:]]
        assert cells and set(cells) == {"100.0"}, line


@pytest.mark.parametrize("iou", ["nocs", "box"])
def test_a_7_degree_turn_about_x_fails_below_7_degrees_only(truth, iou):
    m = compute_nocs_map(predictions(truth, turn("x", 7.0)), iou=iou)
    for category in range(7):  # about x, even a y-symmetric object's y axis tilts by 7°
        assert_pose_ap(m, category, expected_pose_ap(m, 7.0, 0.0), 7.0, 0.0)
    assert m.iou_ap_at(0.25) == 1.0


@pytest.mark.parametrize("iou", ["nocs", "box"])
def test_a_7_degree_turn_about_y_is_ignored_for_symmetric_objects(truth, iou):
    m = compute_nocs_map(predictions(truth, turn("y", 7.0)), iou=iou)
    for category in (BOTTLE, BOWL, CAN):
        assert_pose_ap(m, category, expected_pose_ap(m, 0.0, 0.0), 7.0, 0.0)
    for category in (CAMERA, LAPTOP):
        assert_pose_ap(m, category, expected_pose_ap(m, 7.0, 0.0), 7.0, 0.0)
    # Mugs: the handle is hidden (symmetric) in frames 0 and 2, visible in 1 and 3, and the scores
    # fall with the frame. Below 7°: TP, FP, TP, FP over 4 GT → precision 1, 1/2, 2/3, 1/2 at
    # recall 1/4, 1/4, 2/4, 2/4 → AP = 1/4 · 1 + 1/4 · 2/3 = 5/12; from 7° on, 1.
    mug = expected_pose_ap(m, 7.0, 0.0)
    mug[mug == 0] = 5 / 12
    assert_pose_ap(m, MUG, mug, 7.0, 0.0, atol=1e-7)
    assert m.pose_ap_at(5.0, 2.0, "mug") == pytest.approx(5 / 12, abs=1e-7)
    # the mean row is the mean of the six
    expected_mean = (3 * expected_pose_ap(m, 0.0, 0.0) + 2 * expected_pose_ap(m, 7.0, 0.0) + mug) / 6
    rows = m.degree_thresholds != 7.0
    rows[0] = False
    np.testing.assert_allclose(m.pose_ap[MEAN][rows], expected_mean[rows], rtol=0, atol=1e-7)


@pytest.mark.parametrize("iou", ["nocs", "box"])
def test_a_3_cm_shift_fails_below_3_cm_only(truth, iou):
    m = compute_nocs_map(predictions(truth, move("y", 0.03)), iou=iou)
    for category in range(7):
        assert_pose_ap(m, category, expected_pose_ap(m, 0.0, 3.0), 0.0, 3.0)
    assert m.pose_ap_at(60.0, 2.5) == 0.0 and m.pose_ap_at(1.0, 3.5) == 1.0 and m.pose_ap_at(None, 10.0) == 1.0
    if iou == "box":
        # Same box moved d along its own y axis: the y-overlap is h - d, so IoU = (h - d) / (h + d);
        # the symmetry sweep turns the box about y, which changes no y extent.
        for category in range(6):
            height = SIZES[category][1]
            assert_iou_ap_step(m, category, (height - 0.03) / (height + 0.03))


@pytest.mark.parametrize("iou", ["nocs", "box"])
def test_a_20_percent_larger_box_changes_the_iou_and_no_pose_ap(truth, iou):
    m = compute_nocs_map(predictions(truth, resize(1.2)), iou=iou)
    for category in range(7):
        assert_pose_ap(m, category, expected_pose_ap(m, 0.0, 0.0), 0.0, 0.0)
    if iou == "box":
        # the ground truth's box nests in the prediction's, about the same centre: IoU = 1 / 1.2³
        for category in range(6):
            assert_iou_ap_step(m, category, 1 / 1.2**3)
        summary = m.summary()["mean"]
        assert (summary["IoU25"], summary["IoU50"], summary["IoU75"]) == (1.0, 1.0, 0.0)


def test_the_perturbation_tables_differ_from_each_other(truth):
    """The expected tables are not all the same step: each perturbation moves a different edge."""
    tables = {name: compute_nocs_map(predictions(truth, p), iou="box").pose_ap[MEAN]
              for name, p in (("turn", turn("x", 7.0)), ("move", move("y", 0.03)), ("resize", resize(1.2)))}
    assert not np.array_equal(tables["turn"], tables["move"])
    assert tables["turn"][5, 0] == 0 and tables["turn"][8, 0] == 1  # 5° / 8° at 0 cm
    assert tables["move"][60, 5] == 0 and tables["move"][1, 7] == 1  # 2.5 cm / 3.5 cm at 1°
    assert (tables["resize"][1:] == 1).all()


def test_the_category_rows_are_the_ones_named_here():
    assert CATEGORY_NAMES == ("bottle", "bowl", "camera", "can", "laptop", "mug")
