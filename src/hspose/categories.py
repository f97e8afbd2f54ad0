"""The NOCS category table: every fact about a category is stated once, here.

Ids are 0-based everywhere inside hspose (the network's ``obj_id``); the NOCS files and result
pickles use 1-based class ids, converted at the file boundary with :func:`from_nocs_class_id`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "category_ids",
    "Symmetry",
    "Category",
    "CATEGORIES",
    "CATEGORY_NAMES",
    "NUM_CATEGORIES",
    "MUG_ID",
    "category_id",
    "mean_size_table",
    "symmetry_table",
    "symmetry_flags",
    "from_nocs_class_id",
    "to_nocs_class_id",
    "SYMMETRIC_AT_TEST",
]


@dataclass(frozen=True)
class Symmetry:
    """Object-frame symmetries; the official 4-vector ``sym`` is (rotational_y, xy, xz, yz)."""

    rotational_y: bool = False
    reflect_xy: bool = False
    reflect_xz: bool = False
    reflect_yz: bool = False

    def as_flags(self) -> tuple[float, float, float, float]:
        return (float(self.rotational_y), float(self.reflect_xy), float(self.reflect_xz), float(self.reflect_yz))


@dataclass(frozen=True)
class Category:
    id: int
    name: str
    synset: str
    mean_size_real_mm: tuple[float, float, float]
    mean_size_camera_mm: tuple[float, float, float]
    symmetry: Symmetry


CATEGORIES: tuple[Category, ...] = (
    Category(0, "bottle", "02876657", (87, 220, 89), (81, 218.5, 80.25),
             Symmetry(rotational_y=True, reflect_xy=True, reflect_yz=True)),
    Category(1, "bowl", "02880940", (165, 80, 165), (168.75, 67.75, 168.75),
             Symmetry(rotational_y=True, reflect_xy=True, reflect_yz=True)),
    Category(2, "camera", "02942699", (88, 128, 156), (116, 121.75, 175.5), Symmetry()),
    Category(3, "can", "02946921", (68, 146, 72), (112.5, 188.25, 115),
             Symmetry(rotational_y=True, reflect_xy=True, reflect_xz=True, reflect_yz=True)),
    Category(4, "laptop", "03642806", (346, 200, 335), (145.25, 111.25, 168), Symmetry(reflect_xy=True)),
    # A mug is symmetric only about nothing while its handle is visible; with the handle hidden it
    # is treated as y-rotationally symmetric (see symmetry_flags).
    Category(5, "mug", "03797390", (146, 83, 114), (167.5, 135, 124.25), Symmetry(reflect_xy=True)),
)
CATEGORY_NAMES: tuple[str, ...] = tuple(c.name for c in CATEGORIES)
NUM_CATEGORIES = len(CATEGORIES)
MUG_ID = CATEGORY_NAMES.index("mug")  # the one category with a handle (symmetry_flags, re-centring)

# Categories scored by the y axis alone at test time (the NOCS metric, and R assembly).
SYMMETRIC_AT_TEST: tuple[int, ...] = tuple(c.id for c in CATEGORIES if c.symmetry.rotational_y)


def category_id(category: int | str) -> int:
    """0-based id from an id, a name (``"mug"``) or a ShapeNet synset (``"03797390"``)."""
    if isinstance(category, (int, np.integer)) and not isinstance(category, bool):
        if not 0 <= int(category) < NUM_CATEGORIES:
            raise ValueError(f"category id {category} out of range 0..{NUM_CATEGORIES - 1}")
        return int(category)
    if isinstance(category, str):
        key = category.strip().lower()
        for c in CATEGORIES:
            if key in (c.name, c.synset):
                return c.id
        raise ValueError(f"unknown category {category!r}; known: {', '.join(CATEGORY_NAMES)}")
    raise ValueError(f"category must be an int id or a name, got {type(category).__name__}")


def category_ids(categories, count: int) -> np.ndarray:
    """(count,) int64 ids of ``count`` categories given as names or ids (one name or id for a single
    object); the error names the bad entry, ``categories[i]``, and a wrong count."""
    if isinstance(categories, (str, int, np.integer)):
        categories = [categories]
    categories = list(categories)
    if len(categories) != count:
        raise ValueError(f"got {len(categories)} categories for {count} masks")
    ids = []
    for i, c in enumerate(categories):
        try:
            ids.append(category_id(c.item() if isinstance(c, np.generic) else c))
        except ValueError as error:
            raise ValueError(f"categories[{i}]: {error}") from None
    return np.asarray(ids, dtype=np.int64)


def from_nocs_class_id(class_id: int) -> int:
    """NOCS 1-based class id (1 bottle … 6 mug) → 0-based id."""
    if not 1 <= int(class_id) <= NUM_CATEGORIES:
        raise ValueError(f"NOCS class id {class_id} out of range 1..{NUM_CATEGORIES}")
    return int(class_id) - 1


def to_nocs_class_id(category: int) -> int:
    return category_id(category) + 1


def mean_size_table(source: str = "real") -> np.ndarray:
    """(6, 3) float32 mean box extents x/y/z in metres; ``source`` is ``"real"`` or ``"camera"``.

    The official code regresses sizes as residuals to these means; REAL275 and CAMERA+Real use the
    REAL table, CAMERA-only training the CAMERA table.
    """
    if source == "real":
        rows = [c.mean_size_real_mm for c in CATEGORIES]
    elif source == "camera":
        rows = [c.mean_size_camera_mm for c in CATEGORIES]
    else:
        raise ValueError(f"mean size source must be 'real' or 'camera', got {source!r}")
    return (np.asarray(rows, dtype=np.float64) / 1000.0).astype(np.float32)


def symmetry_flags(category: int, handle_visible: bool = True) -> np.ndarray:
    """(4,) float32 official ``sym`` vector; a mug with a hidden handle counts as y-symmetric."""
    cid = category_id(category)
    if cid == MUG_ID and not handle_visible:
        return np.asarray(Symmetry(rotational_y=True).as_flags(), dtype=np.float32)
    return np.asarray(CATEGORIES[cid].symmetry.as_flags(), dtype=np.float32)


def symmetry_table() -> np.ndarray:
    """(6, 4) float32 symmetry flags per category, mug with its handle visible (test-time table)."""
    return np.stack([symmetry_flags(c.id) for c in CATEGORIES])
