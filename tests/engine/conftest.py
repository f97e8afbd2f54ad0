import pytest


@pytest.fixture(scope="session")
def synthetic_root(tmp_path_factory):
    """A small prepared synthetic NOCS tree (generator + prepare), shared by the engine tests."""
    from hspose.prepare import prepare
    from hspose.synth import generate_dataset

    root = tmp_path_factory.mktemp("synthetic") / "data"
    generate_dataset(root, train_frames=8, test_frames=3, seed=11, workers=1)
    prepare(root, progress=False)
    return root
