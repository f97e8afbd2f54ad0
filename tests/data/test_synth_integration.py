"""prepare on a small synthetic raw tree reproduces the generator's own truth."""

import pickle

import numpy as np
import pytest

from hspose.data.nocs import read_label, read_list


def _generate_dataset():
    try:
        from hspose.synth import generate_dataset
    except ImportError:
        pytest.skip("hspose.synth.generate_dataset is not available")
    return generate_dataset


@pytest.mark.slow
def test_prepare_reproduces_synthetic_truth(tmp_path):
    generate_dataset = _generate_dataset()
    from hspose.prepare import prepare

    root = tmp_path / "synth"
    generate_dataset(root, 12, 6, seed=11, workers=2, noise=False)  # clean depth
    manifest = prepare(root, workers=2, progress=False)
    rot, trans, scale, handle = [], [], [], []
    compared = 0
    for split in ("train", "test"):
        for rel in read_list(root / "Real" / f"{split}_list_all.txt"):
            truth_path = root / "Real" / f"{rel}_truth.pkl"
            truth = pickle.loads(truth_path.read_bytes())
            if not len(truth["class_ids"]):
                continue
            label = read_label(root / "Real" / f"{rel}_label.pkl")
            for i, inst in enumerate(truth["instance_ids"]):
                assert inst in label["instance_ids"].tolist(), (rel, inst, manifest["instances_dropped"])
                j = label["instance_ids"].tolist().index(inst)
                assert label["model_list"][j] == truth["model_list"][i]
                assert label["class_ids"][j] == truth["class_ids"][i]
                R0, R1 = (
                    np.asarray(truth["rotations"][i], np.float64),
                    label["rotations"][j].astype(np.float64),
                )
                rot.append(np.degrees(np.arccos(np.clip((np.trace(R0.T @ R1) - 1) / 2, -1, 1))))
                trans.append(np.linalg.norm(label["translations"][j] - truth["translations"][i]))
                scale.append(abs(label["scales"][j] / truth["scales"][i] - 1))
                if truth["class_ids"][i] == 6:
                    handle.append(int(label["handle_visibility"][j]) == int(truth["handle_visibility"][i]))
                compared += 1
    assert compared > 20
    assert max(rot) < 1.0, max(rot)
    assert max(trans) < 0.002, max(trans)
    assert max(scale) < 0.01, max(scale)
    assert handle and np.mean(handle) >= 0.98, (np.mean(handle), len(handle))
