import numpy as np
import pytest

from hspose.categories import (
    category_id,
    from_nocs_class_id,
    mean_size_table,
    symmetry_flags,
    to_nocs_class_id,
)


def test_tables_match_official_values():
    real = mean_size_table("real")
    assert np.allclose(real[0], [0.087, 0.220, 0.089]) and np.allclose(real[5], [0.146, 0.083, 0.114])
    assert np.allclose(mean_size_table("camera")[0], [0.081, 0.2185, 0.08025])
    assert symmetry_flags("bottle").tolist() == [1, 1, 0, 1]
    assert symmetry_flags("can").tolist() == [1, 1, 1, 1]
    assert symmetry_flags("camera").tolist() == [0, 0, 0, 0]
    assert symmetry_flags("mug").tolist() == [0, 1, 0, 0]
    assert symmetry_flags("mug", handle_visible=False).tolist() == [1, 0, 0, 0]


def test_ids_names_and_round_trip():
    assert category_id("Mug") == 5 and category_id("03797390") == 5 and category_id(2) == 2
    assert all(from_nocs_class_id(to_nocs_class_id(i)) == i for i in range(6))


@pytest.mark.parametrize("bad", ["spoon", 6, -1, 2.5])
def test_unknown_category(bad):
    with pytest.raises(ValueError):
        category_id(bad)


def test_bad_tables():
    with pytest.raises(ValueError, match="real"):
        mean_size_table("nocs")
    with pytest.raises(ValueError, match="1..6"):
        from_nocs_class_id(0)
