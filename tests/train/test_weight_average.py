import json

import pytest
import torch
from safetensors.torch import load_file
from torch import nn

from palm.checkpoint import load_checkpoint
from palm.testing import micro_train_config
from palm.train.trainer import Trainer
from palm.train.weight_average import WeightAverage


def _config(data, out, **kw):
    """The micro training run, with a moving average of the weights (ema_decay 0.9)."""
    return micro_train_config(data, out, **{"ema_decay": 0.9, **kw})


def test_the_average_moves_by_one_minus_its_decay_and_leaves_frozen_weights_alone():
    live = nn.Sequential(nn.Linear(3, 2), nn.BatchNorm1d(2))
    live[1].weight.requires_grad_(False)
    avg = WeightAverage(live, max_decay=0.5, power=1.0)
    assert [avg.decay(s) for s in (0, 1, 3)] == [0.0, 0.5, 0.5]  # 1 - 1/(1 + step), capped at 0.5
    before = live[0].weight.detach().clone()
    with torch.no_grad():
        live[0].weight.add_(2.0)
        live[1].weight.add_(5.0)  # frozen: not averaged
        live[1].running_mean.fill_(7.0)  # a buffer: copied
    avg.update(live, step=1)
    assert torch.allclose(avg.model[0].weight, before + 1.0)
    assert torch.equal(avg.model[1].weight, torch.ones(2))
    assert torch.equal(avg.model[1].running_mean, torch.full((2,), 7.0))
    assert not any(p.requires_grad for p in avg.model.parameters())


@pytest.mark.parametrize("decay", [1.0, -0.1])
def test_a_decay_outside_zero_one_is_refused_by_name(decay):
    with pytest.raises(ValueError, match="ema_decay"):
        WeightAverage(nn.Linear(2, 2), max_decay=decay)


def test_the_checkpoint_holds_the_average_and_a_resumed_run_matches_a_straight_one(expert_dataset, tmp_path):
    straight = Trainer(_config(expert_dataset, tmp_path / "a"))
    straight.fit()
    saved = load_file(str(tmp_path / "a" / "ckpt" / "model.safetensors"))
    average = straight.ema.model.serving_state_dict()
    live = straight.model.serving_state_dict()
    assert all(torch.equal(saved[k], average[k]) for k in saved)
    assert any(not torch.equal(saved[k], live[k]) for k in saved)  # the checkpoint is not the live weights

    Trainer(_config(expert_dataset, tmp_path / "b", steps=2)).fit()
    resumed = Trainer(_config(expert_dataset, tmp_path / "b"))
    assert resumed.step == 2
    resumed.fit()
    for name, mine, theirs in (
        ("average", resumed.ema.model, straight.ema.model),
        ("live", resumed.model, straight.model),
    ):
        a, b = mine.state_dict(), theirs.state_dict()
        assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a), name
    model, meta = load_checkpoint(tmp_path / "b" / "ckpt")
    assert meta["train"]["ema_decay"] == 0.9 and model is not None


def test_validation_scores_the_average(expert_dataset, tmp_path):
    trainer = Trainer(_config(expert_dataset, tmp_path / "v", steps=2, val_episodes=1, val_every=2, val_windows=8))
    trainer.fit()
    kept = json.loads((tmp_path / "v" / "best" / "validation.json").read_text())
    figures = {k: v for k, v in kept.items() if k not in ("step", "score")}
    assert trainer.validate() == pytest.approx(figures)
    with torch.no_grad():  # the live weights answer differently from the average the figures came from
        trainer.ema.model.load_state_dict(trainer.model.state_dict())
    assert trainer.validate() != pytest.approx(figures)
