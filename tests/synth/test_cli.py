import json

from hspose.cli import main


def test_synth_cli_writes_and_resumes(tmp_path):
    out = tmp_path / "synthetic"
    args = ["synth", "--out", str(out), "--train-frames", "2", "--test-frames", "1", "--seed", "5", "--workers", "1"]
    assert main(args) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert (out / "Real" / "train" / "scene_1" / "0000_depth.png").is_file()
    assert (out / "intrinsics.json").is_file() and manifest["seed"] == 5
    first = (out / "Real" / "test" / "scene_1" / "0000_depth.png").stat().st_mtime_ns
    assert main(args) == 0  # re-running skips finished frames
    assert (out / "Real" / "test" / "scene_1" / "0000_depth.png").stat().st_mtime_ns == first
    assert main(["synth", "--out", str(tmp_path / "x"), "--train-frames", "-1", "--test-frames", "0"]) == 2
