import pytest
import torch

from hspose import HSPose, HSPoseConfig
from hspose.checkpoint import load_checkpoint, load_model, save_checkpoint
from hspose.cli import main
from hspose.model.convert import TRAINING_ONLY_PREFIXES, convert_official_state_dict

from official_weights import key_records, make_official_state_dict


@pytest.mark.parametrize("config,preset", [("hspose_k20", "E0"), ("gpv_k10", "A0")])
def test_every_official_key_is_mapped_and_loads_strictly(config, preset):
    official = make_official_state_dict(config, 5)
    converted = convert_official_state_dict(official)
    assert len(converted) == len(key_records(config))
    model = HSPose(HSPoseConfig.preset(preset))
    model.load_state_dict(converted)  # strict
    # a value survives the trip (Conv1d (out, in, 1) → Linear (out, in))
    assert torch.equal(model.rot_y_head.conv1.weight, official["posenet.rot_green.conv1.weight"][..., 0])
    assert torch.equal(model.encoder.conv2.graph_conv.weights, official["posenet.face_recon.conv_2.weights"])


def test_released_checkpoint_names_resconv_and_dropped_heads():
    official = make_official_state_dict("hspose_k20", 6)
    released = {k.replace("STE_layer", "resconv"): v for k, v in official.items()
                if not any(h in k for h in ("conv1d_block", "recon_head", "face_head"))}
    converted = convert_official_state_dict({"posenet_state_dict": released, "epoch": 149})
    assert not any(k.startswith(TRAINING_ONLY_PREFIXES) for k in converted)
    full = convert_official_state_dict(official)
    for key, value in converted.items():
        assert torch.equal(value, full[key])


def test_unknown_and_wrong_shape_keys_are_named():
    official = make_official_state_dict("hspose_k10", 1)
    official["posenet.face_recon.conv_9.weights"] = torch.zeros(1)
    with pytest.raises(ValueError, match="conv_9"):
        convert_official_state_dict(official)
    official = make_official_state_dict("hspose_k10", 1)
    official["posenet.ts.conv4.weight"] = torch.zeros(7, 256, 1)
    with pytest.raises(ValueError, match=r"ts.conv4.weight \(7, 256\)"):
        convert_official_state_dict(official)
    official = make_official_state_dict("hspose_k10", 1)
    del official["posenet.rot_red.bn1.running_var"]
    with pytest.raises(ValueError, match="missing keys: rot_x_head.bn1.running_var"):
        convert_official_state_dict(official)


def test_convert_checkpoint_cli_and_load(tmp_path):
    official = make_official_state_dict("hspose_k10", 2)
    src = tmp_path / "model.pth"
    torch.save({"posenet_state_dict": official, "seed": 1, "epoch": 0}, src)
    out = tmp_path / "ours.pt"
    assert main(["convert-checkpoint", str(src), str(out), "--preset", "D0"]) == 0
    model = load_model(out)
    assert model.config == HSPoseConfig.preset("D0")
    direct = load_model(src)  # official files are converted on load too (default preset E0)
    assert direct.config.num_neighbors == 20
    assert torch.equal(direct.state_dict()["encoder.conv1.ste.weight"], model.state_dict()["encoder.conv1.ste.weight"])
    # GPV weights cannot be loaded as an STE preset
    torch.save({"posenet_state_dict": make_official_state_dict("gpv_k10", 2)}, src)
    assert main(["convert-checkpoint", str(src), str(out), "--preset", "D0"]) == 2


def test_checkpoint_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="cannot read checkpoint"):
        load_checkpoint(bad)
    torch.save({"hello": 1}, bad)
    with pytest.raises(ValueError, match="neither an hspose checkpoint"):
        load_checkpoint(bad)
    path = save_checkpoint(tmp_path / "ok.pt", {"model_config": HSPoseConfig().to_dict(),
                                                "model": HSPose().state_dict()})
    assert not list(tmp_path.glob(".ok.pt.*"))  # no temporary left behind
    assert load_model(path).config == HSPoseConfig()
