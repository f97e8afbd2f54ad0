"""hspose.losses: the HS-Pose training terms as pure functions, and the weighted criterion.

Modules: :mod:`~hspose.losses.pose` (FS-Net-style axis / translation / size terms),
:mod:`~hspose.losses.geometry` (the geometric point term), :mod:`~hspose.losses.symmetry` (point
matching and the symmetry-reconstruction terms), :mod:`~hspose.losses.box_voting` (box-face and
bbox-voting terms), :mod:`~hspose.losses.criterion` (``LossWeights``, ``HSPoseCriterion``).
"""

from hspose.losses.criterion import OFFICIAL_LOSS_NAMES, TERM_NAMES, HSPoseCriterion, LossWeights

__all__ = ["HSPoseCriterion", "LossWeights", "OFFICIAL_LOSS_NAMES", "TERM_NAMES"]
