"""The NOCS reference metric code itself, imported from a checkout, as the metric benchmark's baseline.

    from nocs_reference import load_nocs_reference
    reference = load_nocs_reference("path/to/NOCS_CVPR2019")
    iou_aps, pose_aps = reference.compute_degree_cm_mAP(results, SYNSET_NAMES, log_dir, ...)

The checkout (hughw19/NOCS_CVPR2019 at commit dd58dbf, MIT licence) stays where the user put it:
its ``utils.py`` is imported from there under its own module name, with the checkout's folder first
on ``sys.path`` while it loads (it imports the checkout's ``aligning`` and ``ICP``); nothing of it
is copied into this repository.

``utils.py`` is the Mask R-CNN utility module of the NOCS network, so it imports the training and
alignment stack at the top. The metric (``compute_degree_cm_mAP`` and what it calls:
``compute_3d_matches``, ``compute_3d_iou_new``, ``get_3d_bbox``, ``transform_coordinates_3d``,
``trim_zeros``, ``compute_RT_overlaps``, ``compute_RT_degree_cm_symmetry``,
``compute_match_from_degree_cm``, ``compute_ap_from_matches_scores``) uses only numpy, ``math``,
``os``, ``_pickle`` and ``matplotlib.pyplot``. Each import below is tried for real first and
replaced only where it fails; a replacement raises if anything calls it:

- ``tensorflow`` (the network's graph code), ``skimage.color`` and ``scipy.misc`` (image loading
  and resizing of the training ``Dataset``), ``pycocotools`` (``COCOeval``, ``mask``: the COCO
  evaluation of the detector), ``cv2`` (image rotation and drawing), ``open3d``: none is reached
  from the metric.
- ``ICP`` (the checkout's ``ICP.py``): it imports ``open3d`` and ``matplotlib.mlab.PCA``, which
  matplotlib removed in 3.1; only ``align_ICP`` uses it, never the metric.
- ``aligning`` (the checkout's ``aligning.py``, similarity-transform RANSAC; needs ``cv2``): only
  ``align`` uses it.

``matplotlib`` is real (its ``Agg`` backend); the metric draws its figures and dumps its AP pickles
into the ``log_dir`` it is given. :func:`without_figures` swaps the module's ``plt`` for a
stand-in that accepts every call and draws nothing, so that a timing compares the metric alone.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import importlib.util
import os
import sys
import types
from pathlib import Path

if str(Path(__file__).parent) not in sys.path:  # loaded by file path (the tests), not as a script's sibling
    sys.path.insert(0, str(Path(__file__).parent))
import checkouts  # noqa: E402

__all__ = ["NOCS_REPOSITORY", "NOCS_COMMIT", "SYNSET_NAMES", "check_checkout", "nocs_fingerprint",
           "load_nocs_reference", "without_figures", "stand_ins"]

NOCS_REPOSITORY = "hughw19/NOCS_CVPR2019"
NOCS_COMMIT = "dd58dbf"
# The class list of the NOCS evaluation script (detect_eval.py), index = class id.
SYNSET_NAMES = ("BG", "bottle", "bowl", "camera", "can", "laptop", "mug")
_REQUIRED = ("utils.py", "aligning.py")

# Third-party modules utils.py (and aligning.py) import, with the names imported from them.
_PACKAGES = {
    "tensorflow": (),
    "scipy.misc": (),
    "skimage": (),
    "skimage.color": (),
    "pycocotools": (),
    "pycocotools.cocoeval": ("COCOeval",),
    "pycocotools.mask": (),
    "cv2": (),
    "open3d": (),
}
# The checkout's own modules utils.py imports, with the names it takes from them.
_CHECKOUT_MODULES = {"ICP": (), "aligning": ("estimateSimilarityTransform",)}

_loaded: dict = {}


def check_checkout(repo) -> Path:
    """The checkout's folder, resolved; raises if ``repo`` is not a checkout of the NOCS code.

    Raises:
        FileNotFoundError: ``repo`` does not exist or is not a folder.
        ValueError: naming the files of the NOCS repository that ``repo`` lacks.
    """
    path = checkouts.check_checkout(repo, option="--nocs-repo", repository=NOCS_REPOSITORY, commit=NOCS_COMMIT,
                                    required=_REQUIRED)
    if "def compute_degree_cm_mAP(" not in (path / "utils.py").read_text(errors="replace"):
        raise ValueError(f"--nocs-repo {str(repo)!r}: utils.py has no compute_degree_cm_mAP (expected "
                         f"{NOCS_REPOSITORY} at {NOCS_COMMIT})")
    return path


def nocs_fingerprint(repo) -> str:
    """12 hex digits of a SHA-256 of the checkout's ``utils.py`` (to tell runs on other sources apart)."""
    return hashlib.sha256((check_checkout(repo) / "utils.py").read_bytes()).hexdigest()[:12]


class _Refused(types.ModuleType):
    """A module that stands in for an import the metric never reaches; any use of it raises."""

    def __init__(self, name: str, names=()):
        super().__init__(name)
        for attribute in names:
            setattr(self, attribute, self._refuse)

    def _refuse(self, *_args, **_kwargs):
        raise RuntimeError(f"{self.__name__} is a stand-in: the NOCS metric never uses it")

    def __getattr__(self, attribute):
        if attribute.startswith("__"):
            raise AttributeError(attribute)
        raise RuntimeError(f"{self.__name__}.{attribute} is a stand-in: the NOCS metric never uses it")


def _import_or_stand_in(name: str, names) -> bool:
    """Import ``name`` for real, or register a stand-in for it; True if it got a stand-in."""
    if name in sys.modules:
        return False
    try:
        importlib.import_module(name)
        return False
    except Exception:  # noqa: BLE001 - any failure (ImportError, a removed API) gets the stand-in
        pass
    sys.modules[name] = _Refused(name, names)
    parent, _, child = name.rpartition(".")
    if parent and parent in sys.modules:
        with contextlib.suppress(AttributeError, TypeError):
            setattr(sys.modules[parent], child, sys.modules[name])
    return True


def load_nocs_reference(repo) -> types.ModuleType:
    """The checkout's ``utils.py`` as a module (imported once per process).

    The stand-ins and the checkout's own modules are in ``sys.modules`` only while ``utils.py``
    imports them (it keeps its references): a library that looks for, say, ``tensorflow`` in
    ``sys.modules`` (matplotlib does, for its unit conversion) must not find a stand-in there.
    """
    path = check_checkout(repo)
    if _loaded:
        if _loaded["path"] != path:
            raise ValueError(f"the NOCS code was already imported from {_loaded['path']}; one checkout per process")
        return _loaded["module"]
    os.environ.setdefault("MPLBACKEND", "Agg")  # figures go to files only
    replaced = [name for name, names in _PACKAGES.items() if _import_or_stand_in(name, names)]
    sys.path.insert(0, str(path))
    try:
        replaced += [name for name, names in _CHECKOUT_MODULES.items() if _import_or_stand_in(name, names)]
        spec = importlib.util.spec_from_file_location("nocs_reference_utils", path / "utils.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(path))
        for name in [*replaced, *_CHECKOUT_MODULES]:
            sys.modules.pop(name, None)
    _loaded.update(path=path, module=module, stand_ins=sorted(replaced))
    return module


def stand_ins() -> list[str]:
    """The imports of the loaded reference that got a stand-in (those that failed here)."""
    return list(_loaded.get("stand_ins", ()))


class _NoFigure:
    """Accepts any attribute, call or context use and draws nothing."""

    def __getattr__(self, _attribute):
        return self

    def __call__(self, *_args, **_kwargs):
        return self


@contextlib.contextmanager
def without_figures(module: types.ModuleType):
    """Within the block, the reference module's ``plt`` draws nothing (its AP pickles are still written)."""
    real = module.plt
    module.plt = _NoFigure()
    try:
        yield
    finally:
        module.plt = real
