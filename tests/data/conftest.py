import shutil

import nocs_tree
import pytest


@pytest.fixture(scope="session")
def raw_tree(tmp_path_factory):
    """A raw tiny tree (Real train/test + CAMERA train) and its truth; do not modify (copy first)."""
    root = tmp_path_factory.mktemp("raw")
    truth = nocs_tree.build_real_tree(root)
    truth.update(nocs_tree.build_camera_tree(root))
    return root, truth


@pytest.fixture(scope="session")
def prepared_tree(raw_tree, tmp_path_factory):
    from hspose.prepare import prepare

    root = tmp_path_factory.mktemp("prepared") / "tree"
    shutil.copytree(raw_tree[0], root)
    manifest = prepare(root, progress=False)
    return root, raw_tree[1], manifest
