"""``hspose prepare``: the offline tool that turns raw NOCS downloads (or a synthetic tree) into the
SPD-style preprocessed files that :mod:`hspose.data` reads at run time.

Level 3 (it reads the raw files through :mod:`hspose.data.nocs` and names every path through
:mod:`hspose.nocs_layout`). Modules: ``driver`` (the stages, resuming, shards, validation),
``models`` (model-point pickles and mug meta), ``frames`` (one label per frame) with ``poses``
(the pose fit per instance), ``solvers`` (Umeyama, RANSAC, PnP), ``meshes`` (OBJ reading and
surface sampling) and ``journal`` (what a re-run may skip).
"""

from hspose.prepare.driver import prepare, validate
from hspose.prepare.frames import PrepareConfig
from hspose.prepare.models import prepare_models

__all__ = ["prepare", "validate", "PrepareConfig", "prepare_models"]
