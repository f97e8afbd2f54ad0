"""The official-code loader of the speed benchmarks refuses a folder that is not a checkout, by name."""

import pytest
from benchmark_scripts import load_benchmark_script


@pytest.fixture(scope="module")
def official_code():
    return load_benchmark_script("official_code")


def test_missing_folder_is_named(official_code, tmp_path):
    missing = tmp_path / "no-such-checkout"
    with pytest.raises(FileNotFoundError, match=r"no-such-checkout.*no such folder.*HS-Pose at 8bfc2ff"):
        official_code.load_official(missing, "D0", training=False)


def test_folder_without_the_official_files_is_refused(official_code, tmp_path):
    (tmp_path / "network").mkdir()
    (tmp_path / "network" / "HSPose.py").write_text("")
    with pytest.raises(ValueError, match=r"not a checkout of Lynne-Zheng-Linfang/HS-Pose.*missing config/config.py"):
        official_code.load_official(tmp_path, "D0", training=False)
    # Nothing was imported from the folder: the check comes before any import.
    assert not official_code._loaded


def test_a_file_is_not_a_checkout(official_code, tmp_path):
    file = tmp_path / "HSPose.py"
    file.write_text("")
    with pytest.raises(FileNotFoundError, match="no such folder"):
        official_code.check_checkout(file)


def test_presets_the_official_code_cannot_build_are_refused(official_code, tmp_path):
    for name in official_code.REQUIRED_FILES:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text("")
    with pytest.raises(ValueError, match="full model only.*got preset 'A0'"):
        official_code.load_official(tmp_path, "A0", training=False)


def test_training_batch_carries_the_official_loader_keys(official_code):
    import math

    import torch

    from hspose.structures import PoseSample

    g = torch.Generator().manual_seed(0)
    b = 5
    size = torch.rand(b, 3, generator=g) * 0.2 + 0.05
    sample = PoseSample(torch.randn(b, 64, 3, generator=g), torch.arange(b), torch.eye(3).repeat(b, 1, 1),
                        torch.zeros(b, 3), size, size * 0.9, torch.zeros(b, 4),
                        (torch.rand(b, 32, 3, generator=g) - 0.5) * size.unsqueeze(1))
    batch = official_code.official_training_batch(sample, torch.Generator().manual_seed(1))
    assert set(batch) == {"PC", "obj_id", "gt_R", "gt_t", "gt_s", "mean_shape", "sym", "aug_bb", "aug_rt_t",
                          "aug_rt_r", "model_point", "nocs_scale"}
    torch.testing.assert_close(batch["gt_s"], size - size * 0.9)  # the size residual (fsnet_scale)
    torch.testing.assert_close(batch["nocs_scale"], size.norm(dim=-1))
    torch.testing.assert_close(batch["model_point"] * batch["nocs_scale"].view(-1, 1, 1), sample.model_points)
    assert ((batch["aug_bb"] >= 0.8) & (batch["aug_bb"] <= 1.2)).all()
    assert (batch["aug_rt_t"].abs() <= 0.05).all()
    rotation = batch["aug_rt_r"]
    torch.testing.assert_close(rotation @ rotation.transpose(1, 2), torch.eye(3).expand(b, 3, 3))
    # Three rotations of at most 15° each: the composite turns by at most 45°.
    angle = torch.acos(((rotation.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1))
    assert (angle <= math.radians(45) + 1e-6).all() and (angle > 0).all()


def test_symmetry_flags_set_only_the_y_axis_column(official_code):
    import torch

    sym = official_code.symmetry_flags(torch.tensor([True, False, True]))
    assert sym.tolist() == [[1.0, 0, 0, 0], [0.0, 0, 0, 0], [1.0, 0, 0, 0]]
