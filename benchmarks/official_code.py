"""The official HS-Pose code itself, imported from a checkout, as the speed benchmarks' baseline.

    from official_code import load_official
    official = load_official("path/to/HS-Pose", "D0", training=False)
    official.load_weights(official_state_dict)       # the dict hspose loads, converted
    rotation, translation, size = official.infer(points, category)

The checkout (Lynne-Zheng-Linfang/HS-Pose at commit 8bfc2ff, MIT licence) stays where the user
put it: its folder goes first on ``sys.path`` and its own modules (``network``, ``losses``,
``tools``, ``config``, …) are imported from there; nothing of it is copied into this repository.

What is stubbed, and why the computation never reaches it:

- ``mmcv`` (``Config``) and ``detectron2`` (``config.CfgNode``, ``solver.WarmupCosineLR``,
  ``solver.WarmupMultiStepLR``): ``network/HSPose.py`` imports ``tools.training_utils`` for
  ``get_gt_v``, and that module imports them for the learning-rate schedule and the optimiser
  set-up of ``engine/train.py``, which a forward/backward step never calls. The stubs raise if
  anything does call them.
- ``termcolor`` (``colored``) and ``six`` (``moves.input``): the same chain imports
  ``tools/logger.py`` (tensorpack's logger, for the scheduler's messages); the scheduler never runs,
  so nothing logs through it. ``colored`` returns the text unchanged; ``input`` raises.
- absl flags: ``config/config.py`` defines them; an empty command line is parsed, so every flag
  holds the official config's default, then the two a run varies are set: ``train`` (0 for
  inference, as ``evaluation/evaluate.py`` sets it before building the network; 1 for training,
  as ``engine/train.py`` runs) and ``gcn_n_num`` (10 for D0, 20 for E0: the receptive-field and
  ORL neighbours).

Inference is what ``evaluation/evaluate.py`` runs per batch: the network's forward (``posenet``
behind ``HSPose.forward``) and ``tools.geom_utils.generate_RT``, under ``torch.no_grad()``.
Training is ``HSPose.forward(..., do_loss=True)`` (its in-forward augmentation, its four loss
modules with the ``PoseNet_only`` term lists) and the backward of the summed terms, as
``engine/train.py`` does, optionally with anomaly detection on (as that script sets it at import).
"""

from __future__ import annotations

import contextlib
import hashlib
import sys
import types
import warnings
from pathlib import Path

import torch

if str(Path(__file__).parent) not in sys.path:  # loaded by file path (the tests), not as a script's sibling
    sys.path.insert(0, str(Path(__file__).parent))
import checkouts  # noqa: E402

__all__ = ["OFFICIAL_REPOSITORY", "OFFICIAL_COMMIT", "REQUIRED_FILES", "OfficialHSPose", "load_official",
           "check_checkout", "official_fingerprint", "record_keep_sets", "synthetic_official_weights",
           "symmetry_flags", "official_training_batch", "WEIGHTS_SEED", "record_neighbour_sets", "load_pair"]

OFFICIAL_REPOSITORY = "Lynne-Zheng-Linfang/HS-Pose"
OFFICIAL_COMMIT = "8bfc2ff"
# Files the benchmarks import or whose definitions they rely on; a folder without them is not a checkout.
REQUIRED_FILES = ("config/config.py", "network/HSPose.py", "network/fs_net_repo/PoseNet9D.py",
                  "network/fs_net_repo/FaceRecon.py", "network/fs_net_repo/gcn3d.py", "tools/geom_utils.py",
                  "tools/training_utils.py", "losses/fs_net_loss.py", "engine/organize_loss.py",
                  "datasets/data_augmentation.py")
# The checkout's top-level packages: they must come from the checkout, not from anything already imported.
_TOP_LEVEL = ("config", "network", "losses", "tools", "engine", "datasets")
# Neighbours per preset (the official flag gcn_n_num drives both the RF-F and the ORL searches).
_NEIGHBOURS = {"D0": 10, "E0": 20}
_TRAINING_ONLY = ("posenet.face_recon.conv1d_block", "posenet.face_recon.face_head",
                  "posenet.face_recon.recon_head")

_PARITY_CONFIG = {"D0": "hspose_k10", "E0": "hspose_k20"}
WEIGHTS_SEED = 1001  # the parity cases' weight seed (tests/data_files/parity)

_loaded: dict = {}


def check_checkout(repo) -> Path:
    """The checkout's folder, resolved; raises if ``repo`` is not a checkout of the official code.

    Raises:
        FileNotFoundError: ``repo`` does not exist or is not a folder.
        ValueError: naming the files of the official repository that ``repo`` lacks.
    """
    return checkouts.check_checkout(repo, option="--official-repo", repository=OFFICIAL_REPOSITORY,
                                    commit=OFFICIAL_COMMIT, required=REQUIRED_FILES)


def official_fingerprint(repo) -> str:
    """12 hex digits of a SHA-256 over the network and tools sources the benchmarks run (to compare runs)."""
    path = check_checkout(repo)
    digest = hashlib.sha256()
    for name in REQUIRED_FILES + ("network/fs_net_repo/PoseR.py", "network/fs_net_repo/PoseTs.py",
                                  "tools/rot_utils.py", "losses/recon_loss.py", "losses/geometry_loss.py",
                                  "losses/prop_loss.py"):
        file = path / name
        if file.is_file():
            digest.update(name.encode())
            digest.update(file.read_bytes())
    return digest.hexdigest()[:12]


def _refuse(*_args, **_kwargs):
    raise RuntimeError("this stub stands in for mmcv / detectron2, which the official training set-up "
                       "(learning-rate schedule, optimiser) imports; a forward/backward step never calls it")


def _plain(text, *_args, **_kwargs):
    return text


def _install_stubs() -> None:
    """The names listed in the module docstring, each only where the real package is absent."""
    stubs = {"mmcv": {"Config": _refuse},
             "termcolor": {"colored": _plain},
             "six": {},
             "six.moves": {"input": _refuse},
             "detectron2": {},
             "detectron2.config": {"CfgNode": _refuse},
             "detectron2.solver": {"WarmupCosineLR": _refuse, "WarmupMultiStepLR": _refuse}}
    for name, attributes in stubs.items():
        if name in sys.modules:
            continue
        try:
            __import__(name)
            continue
        except ImportError:
            pass
        module = types.ModuleType(name)
        module.__dict__.update(attributes)
        sys.modules[name] = module
    for parent, child in (("detectron2", "config"), ("detectron2", "solver"), ("six", "moves")):
        setattr(sys.modules[parent], child, sys.modules[f"{parent}.{child}"])


def _import_checkout(path: Path) -> dict:
    """Import the checkout's modules once per process (absl defines its flags only once)."""
    if _loaded:
        if _loaded["path"] != path:
            raise ValueError(f"the official code was already imported from {_loaded['path']}; one checkout "
                             "per process")
        return _loaded
    for name in _TOP_LEVEL:
        module = sys.modules.get(name)
        if module is not None and not str(getattr(module, "__file__", "") or "").startswith(str(path)):
            raise ValueError(f"a module named {name!r} is already imported from {module.__file__}; the official "
                             f"code's package of that name cannot be imported in this process")
    _install_stubs()
    # Its losses call torch.cross without dim= once per step; the deprecation says nothing about speed.
    warnings.filterwarnings("ignore", message="Using torch.cross without specifying the dim arg")
    sys.path.insert(0, str(path))
    try:
        import absl.flags
        import config.config  # noqa: F401  (defines the flags)
        from network.HSPose import HSPose
        from tools.geom_utils import generate_RT
    except ImportError as error:
        raise ImportError(f"importing the official code from {path} failed: {error} (its network needs "
                          "absl-py, numpy, opencv-python and matplotlib)") from error
    flags = absl.flags.FLAGS
    if not flags.is_parsed():
        flags(["official"])  # no arguments: every flag keeps the official config's default
    _loaded.update(path=path, HSPose=HSPose, generate_RT=generate_RT, FLAGS=flags)
    return _loaded


@contextlib.contextmanager
def record_keep_sets():
    """Record the pooling keep-sets the official code draws (``torch.randperm``) during the block.

    The official ``Pool_layer`` draws them from the global RNG; hspose takes them as
    ``neighbors={"pool1_keep": …, "pool2_keep": …}``, so both can pool the same points when their
    outputs are compared. Timed calls never run inside this.
    """
    drawn: list[torch.Tensor] = []
    original = torch.randperm

    def recording(*args, **kwargs):
        result = original(*args, **kwargs)
        drawn.append(result)
        return result

    torch.randperm = recording
    try:
        yield drawn
    finally:
        torch.randperm = original


# The official FaceRecon's kNN searches in call order, by hspose's injection tags: per HS-layer its
# receptive field (RF-P for conv_0, RF-F after) then its ORL neighbours; each Pool_layer's search.
_SEARCH_TAGS = ("conv0_rfp", "conv0_orl", "conv1_rff", "conv1_orl", "pool1", "conv2_rff", "conv2_orl",
                "conv3_rff", "conv3_orl", "pool2", "conv4_rff", "conv4_orl")


@contextlib.contextmanager
def record_neighbour_sets():
    """Record every neighbour set the official network computes within the block (one forward).

    Yields a dict that, once the block has closed, maps hspose's injection tags (``conv{i}_rfp``,
    ``conv{i}_rff``, ``conv{i}_orl``, ``pool1``, ``pool2``, ``upsample_nn1``, ``upsample_nn2``) to
    the official indices, for ``HSPose.forward(neighbors=...)``: hspose then uses exactly the
    official neighbour sets, and what is left to compare is the rest of the computation. Empty if
    the block did not run exactly one official forward. Timed calls never run inside.
    """
    gcn3d = sys.modules["network.fs_net_repo.gcn3d"]
    originals = gcn3d.get_neighbor_index, gcn3d.get_nearest_index
    searches: list[torch.Tensor] = []
    nearest: list[torch.Tensor] = []

    def neighbours(vertices, neighbor_num):
        searches.append(originals[0](vertices, neighbor_num))
        return searches[-1]

    def nearest_index(target, source):
        nearest.append(originals[1](target, source))
        return nearest[-1]

    recorded: dict[str, torch.Tensor] = {}
    gcn3d.get_neighbor_index, gcn3d.get_nearest_index = neighbours, nearest_index
    try:
        yield recorded
    finally:
        gcn3d.get_neighbor_index, gcn3d.get_nearest_index = originals
        if len(searches) == len(_SEARCH_TAGS) and len(nearest) == 2:
            recorded.update(zip(_SEARCH_TAGS, searches))
            recorded["upsample_nn1"], recorded["upsample_nn2"] = (n.squeeze(-1) for n in nearest)


class OfficialHSPose:
    """The official network of one preset, built by its own code, in inference or training form."""

    def __init__(self, repo, preset: str, *, training: bool, device="cpu"):
        key = preset.upper()
        if key not in _NEIGHBOURS:
            raise ValueError(f"the official HS-Pose code builds the full model only (D0 with 10 neighbours, "
                             f"E0 with 20); got preset {preset!r}")
        self.path = check_checkout(repo)
        self.preset, self.training = key, bool(training)
        self.device = torch.device(device)
        self._code = _import_checkout(self.path)
        self._set_flags()
        self.network = self._code["HSPose"]("PoseNet_only").to(self.device)
        self.network.train(self.training)

    @property
    def flags(self):
        return self._code["FLAGS"]

    def _set_flags(self) -> None:
        self.flags.train = 1 if self.training else 0
        self.flags.gcn_n_num = _NEIGHBOURS[self.preset]

    def load_weights(self, official_state_dict) -> None:
        """Load an official ``posenet_state_dict`` (keys ``posenet.…``), strictly.

        For inference the training-only branches are dropped first, as ``evaluation/evaluate.py`` does.
        """
        state = {k: v for k, v in official_state_dict.items()
                 if self.training or not k.startswith(_TRAINING_ONLY)}
        self.network.load_state_dict(state, strict=True)

    def infer(self, points, category, mean_shape, sym):
        """(pred_RT (B, 4, 4), pred_s (B, 3)) as the evaluation script computes them (call under no_grad)."""
        self._set_flags()
        output = self.network(PC=points, obj_id=category, mean_shape=mean_shape, sym=sym)
        pred_rt = self._code["generate_RT"]([output["p_green_R"], output["p_red_R"]],
                                             [output["f_green_R"], output["f_red_R"]], output["Pred_T"],
                                             mode="vec", sym=sym)
        return pred_rt, output["Pred_s"] + mean_shape

    def training_loss(self, batch: dict) -> tuple[torch.Tensor, dict]:
        """(total loss, output_dict) of ``HSPose.forward(..., do_loss=True)`` on ``batch`` (the loader's keys)."""
        self._set_flags()
        output, losses = self.network(do_loss=True, **batch)
        total = sum(sum(group.values()) for group in losses.values())
        return total, output

    def set_augmentation(self, enabled: bool) -> None:
        """Augmentation probabilities: the official config's defaults, or 0 (to compare outputs)."""
        defaults = {name: self.flags[name].default for name in ("aug_pc_pro", "aug_rt_pro", "aug_bb_pro",
                                                                  "aug_bc_pro")}
        for name, value in defaults.items():
            setattr(self.flags, name, value if enabled else 0.0)


def load_official(repo, preset: str, *, training: bool, device="cpu") -> OfficialHSPose:
    """:class:`OfficialHSPose` from the checkout at ``repo`` (see the module docstring)."""
    return OfficialHSPose(repo, preset, training=training, device=device)


def synthetic_official_weights(preset: str, seed: int = WEIGHTS_SEED):
    """The parity recipe's official state dict (tests/official_weights.py), training heads included.

    Random BatchNorm statistics and affine terms, so no layer is an identity; hspose loads the same
    dict through ``hspose.model.convert.convert_official_state_dict``.
    """
    key = preset.upper()
    if key not in _PARITY_CONFIG:
        raise ValueError(f"no official weights recipe for preset {preset!r} (D0 or E0)")
    tests = str(Path(__file__).resolve().parents[1] / "tests")
    if tests not in sys.path:
        sys.path.insert(0, tests)
    from official_weights import make_official_state_dict

    return make_official_state_dict(_PARITY_CONFIG[key], seed)


def load_pair(repo, preset: str, *, training: bool, device="cpu", with_official: bool = True):
    """(hspose model, official network or None) on the same weights, for a side-by-side benchmark.

    With a checkout at ``repo`` both take :func:`synthetic_official_weights` (hspose through
    ``convert_official_state_dict``); the official network is built only if ``with_official`` (a
    worker timing hspose alone needs only the weights) and is put in eval mode unless ``training``.
    Without ``repo`` (None) the
    hspose model has the weights of ``torch.manual_seed(0)``, the same in every process, and there
    is no official network. The hspose model stays on the CPU in its default (train) mode.

    Raises:
        FileNotFoundError, ValueError: ``repo`` is not a checkout (see :func:`check_checkout`).
    """
    from hspose import HSPose, HSPoseConfig
    from hspose.model.convert import convert_official_state_dict

    if repo is None:
        torch.manual_seed(0)
        return HSPose(HSPoseConfig.preset(preset)), None
    weights = synthetic_official_weights(preset)
    model = HSPose(HSPoseConfig.preset(preset))
    model.load_state_dict(convert_official_state_dict(weights))
    if not with_official:
        return model, None
    official = load_official(repo, preset, training=training, device=device)
    official.load_weights(weights)
    if not training:
        official.network.eval()
    return model, official


def symmetry_flags(symmetric: torch.Tensor) -> torch.Tensor:
    """(B, 4) official ``sym_info`` for inference: column 0 (y-axis symmetry) from a (B,) bool."""
    sym = torch.zeros(symmetric.shape[0], 4, device=symmetric.device)
    sym[:, 0] = symmetric.float()
    return sym


def official_training_batch(sample, generator: torch.Generator) -> dict:
    """The official loader's keys for a batched hspose ``PoseSample`` (plus its augmentation draws).

    ``gt_s`` is the size residual (``fsnet_scale``), ``model_point`` the model in NOCS units and
    ``nocs_scale`` the box diagonal (the NOCS normalisation); ``aug_bb``, ``aug_rt_t`` and
    ``aug_rt_r`` are drawn in the ranges of the official ``generate_aug_parameters`` (box factors
    0.8-1.2, shifts up to 50 mm, rotations up to 15 degrees per axis).
    """
    b = sample.points.shape[0]
    like = sample.points  # dtype and device of every draw
    nocs_scale = sample.size.norm(dim=-1)
    angles = (torch.rand(b, 3, generator=generator) * 30 - 15).deg2rad()
    cx, cy, cz = angles.cos().unbind(-1)
    sx, sy, sz = angles.sin().unbind(-1)
    one, zero = torch.ones(b), torch.zeros(b)
    rx = torch.stack([one, zero, zero, zero, cx, -sx, zero, sx, cx], -1).view(b, 3, 3)
    ry = torch.stack([cy, zero, sy, zero, one, zero, -sy, zero, cy], -1).view(b, 3, 3)
    rz = torch.stack([cz, -sz, zero, sz, cz, zero, zero, zero, one], -1).view(b, 3, 3)
    return dict(PC=sample.points, obj_id=sample.category, gt_R=sample.rotation, gt_t=sample.translation,
                gt_s=sample.size - sample.mean_size, mean_shape=sample.mean_size, sym=sample.symmetry,
                aug_bb=(torch.rand(b, 3, generator=generator) * 0.4 + 0.8).to(like),
                aug_rt_t=((torch.rand(b, 3, generator=generator) * 2 - 1) * 0.05).to(like),
                aug_rt_r=(rz @ ry @ rx).to(like),
                model_point=sample.model_points / nocs_scale.view(-1, 1, 1),
                nocs_scale=nocs_scale)
