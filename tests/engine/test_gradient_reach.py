"""Every loss term's gradient reaches the parameters it should: a detached tensor, a dead term
or a broken head wiring shows up here as a silent zero."""

import pytest
import torch
from engine_helpers import tiny_overrides

from hspose.config import load_config
from hspose.engine.train import Trainer, collate
from hspose.losses.criterion import TERM_NAMES

ROT = ("rot_y_head.", "rot_x_head.")
# term → parameter-name prefixes that must receive a non-zero gradient from that term alone
EXPECTED = {
    "axis_y_l1": ("rot_y_head.", "encoder."),
    "axis_y_cosine": ("rot_y_head.", "encoder."),
    "axis_x_l1": ("rot_x_head.", "encoder."),
    "axis_x_cosine": ("rot_x_head.", "encoder."),
    "axis_orthogonality": (*ROT, "encoder."),
    "translation": ("ts_head.", "encoder."),
    "size_residual": ("ts_head.", "encoder."),
    "axis_confidence": (*ROT, "encoder."),
    "face_point": ("box_face_head.", "point_mlp.", "encoder."),
    "face_confidence": ("box_face_head.", "point_mlp.", "encoder."),
    "box_vote_plane": ("box_face_head.", "point_mlp.", "encoder."),
    "box_vote_rotation": ("box_face_head.", *ROT, "encoder."),
    "box_vote_translation": ("box_face_head.", "ts_head.", "encoder."),
    "box_vote_size": ("box_face_head.", "ts_head.", "encoder."),
    "box_vote_self": ("box_face_head.", "point_mlp.", "encoder."),
    "geometric_point": (*ROT, "ts_head.", "encoder."),
    "point_matching": (*ROT, "ts_head.", "encoder."),
    "symmetry_reconstruction": ("recon_head.", "point_mlp.", "encoder."),
    "symmetry_pose": ("recon_head.", *ROT, "ts_head.", "encoder."),
}
# parameters no single term reaches by design: none (checked on the sum below)


@pytest.fixture(scope="module")
def setup(synthetic_root, tmp_path_factory):
    extra = {"model.head_dropout": 0.0, "train.batch_size": 8}
    config = load_config(None, tiny_overrides(synthetic_root, tmp_path_factory.mktemp("reach"), 1, **extra))
    trainer = Trainer(config)
    dataset, _ = trainer.datasets()
    # every category with a defined x axis and one with y symmetry, so each term has samples to act on
    categories = dataset.datasets[0].categories
    picks = [int(next(i for i in range(len(categories)) if categories[i] == c)) for c in sorted(set(categories))]
    picks = (picks * 8)[:8]
    batch = collate([dataset[i] for i in picks])
    trainer.model.train()
    output = trainer.model(batch.points, batch.category, generator=torch.Generator().manual_seed(0))
    terms = trainer.criterion(output, batch)
    return trainer, terms


def _reached(model, value):
    params = dict(model.named_parameters())
    grads = torch.autograd.grad(value, list(params.values()), retain_graph=True, allow_unused=True)
    return {name for (name, _), g in zip(params.items(), grads) if g is not None and bool(g.abs().sum() > 0)}


def test_every_term_is_active_and_finite(setup):
    _, terms = setup
    assert tuple(terms) == TERM_NAMES
    for name, value in terms.items():
        assert torch.isfinite(value) and value.requires_grad, name
        assert float(value.detach()) > 0, f"{name} is exactly 0 on an untrained model"


@pytest.mark.parametrize("term", TERM_NAMES)
def test_term_gradient_reaches_its_parameters(setup, term):
    trainer, terms = setup
    reached = _reached(trainer.model, terms[term])
    for prefix in EXPECTED[term]:
        hit = [n for n in reached if n.startswith(prefix)]
        assert hit, f"{term}: no gradient reaches {prefix}* (reached: {sorted({n.split('.')[0] for n in reached})})"
    # the heads' output layers a term acts through get a gradient in their weights, not only a bias
    for prefix in EXPECTED[term]:
        if prefix in ("rot_y_head.", "rot_x_head.", "ts_head."):
            assert f"{prefix}conv4.weight" in reached, f"{term}: {prefix}conv4.weight gets no gradient"


def test_total_loss_reaches_every_parameter(setup):
    trainer, terms = setup
    total = torch.stack(list(terms.values())).sum()
    reached = _reached(trainer.model, total)
    missing = [n for n, _ in trainer.model.named_parameters() if n not in reached]
    assert not missing, missing
