"""Training loop: seeded crops, TSUD schedule, weighted loss, crash-and-resume equality."""
import pytest
import torch

from bayesrisk.bins import make_bin_edges
from bayesrisk.stereo.models.gwcnet import GwcNet, GwcNetConfig
from bayesrisk.stereo.training import EpochSeededCrops, TrainConfig, stereo_loss, train_stereo_model


def _model(seed=0):
    torch.manual_seed(seed)
    return GwcNet(GwcNetConfig.preset("small", max_disp=16))


def _edges():
    return torch.as_tensor(make_bin_edges(16, 0.0, 16.0), dtype=torch.float32)


def test_crops_depend_only_on_seed_epoch_and_index(tiny_stereo):
    a = EpochSeededCrops(tiny_stereo, (16, 32), seed=3)
    b = EpochSeededCrops(tiny_stereo, (16, 32), seed=3)
    a.set_epoch(2)
    b.set_epoch(2)
    assert torch.equal(a[1]["left"], b[1]["left"])
    b.set_epoch(3)
    assert not torch.equal(a[1]["left"], b[1]["left"])
    assert set(a[0]) == {"name", "left", "right", "disparity", "valid"}
    with pytest.raises(ValueError, match="smaller than the crop size"):
        EpochSeededCrops(tiny_stereo, (64, 64))[0]


def test_train_config_validates():
    with pytest.raises(ValueError, match="epochs"):
        TrainConfig(epochs=0)
    with pytest.raises(ValueError, match="tsud_quantile"):
        TrainConfig(tsud_quantile=1.5)
    with pytest.raises(ValueError, match="optimizer"):
        TrainConfig(optimizer="lbfgs")
    assert TrainConfig(epochs=10, tsud_start=0.5).tsud_first_epoch == 5
    assert TrainConfig(tsud_quantile=None).tsud_first_epoch is None


def test_pixel_weights_scale_the_loss(tiny_stereo):
    model = _model().train()
    s = tiny_stereo[0]
    out = model(s["left"][None], s["right"][None])
    disp, valid = s["disparity"][None], s["valid"][None]
    plain, _, _ = stereo_loss(out, disp, valid, _edges(), model.heads_weights)
    ones, _, _ = stereo_loss(out, disp, valid, _edges(), model.heads_weights, pixel_weight=torch.ones_like(disp))
    twos, _, _ = stereo_loss(out, disp, valid, _edges(), model.heads_weights, pixel_weight=2 * torch.ones_like(disp))
    torch.testing.assert_close(plain, ones)
    torch.testing.assert_close(2 * plain, twos)


class _CrashAt:
    """Dataset wrapper that raises once at (epoch, index), like a process killed mid-epoch."""

    def __init__(self, dataset, epoch, index):
        self.dataset, self.crash, self.epoch, self.armed = dataset, (epoch, index), 0, True

    def set_epoch(self, e):
        self.epoch = e
        self.dataset.set_epoch(e)

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, i):
        if self.armed and (self.epoch, i) == self.crash:
            self.armed = False
            raise KeyboardInterrupt("simulated kill")
        return self.dataset[i]


def test_resume_after_a_crash_mid_epoch_equals_an_uninterrupted_run(tiny_stereo, tmp_path):
    cfg = TrainConfig(epochs=3, batch_size=2, lr=1e-3, seed=1, tsud_quantile=0.9, tsud_start=0.5)
    crops = EpochSeededCrops(tiny_stereo, (32, 48), seed=1)
    ref = _model()
    hist_ref = train_stereo_model(ref, crops, _edges(), cfg, verbose=0)

    ckpt = tmp_path / "ckpt.bayesrisk"
    crashing = _CrashAt(EpochSeededCrops(tiny_stereo, (32, 48), seed=1), epoch=1, index=2)
    with pytest.raises(KeyboardInterrupt):
        train_stereo_model(_model(), crashing, _edges(), cfg, checkpoint_path=ckpt, verbose=0)
    assert ckpt.exists()
    resumed = _model(seed=99)  # different init: everything must come from the checkpoint
    hist = train_stereo_model(resumed, crashing, _edges(), cfg, checkpoint_path=ckpt, resume=True, verbose=0)
    assert [h["epoch"] for h in hist] == [0, 1, 2]
    for (name, a), b in zip(ref.state_dict().items(), resumed.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=name)
    assert [h["loss"] for h in hist] == pytest.approx([h["loss"] for h in hist_ref], abs=0)


def test_resume_refuses_a_different_configuration(tiny_stereo, tmp_path):
    ckpt = tmp_path / "c.bayesrisk"
    crops = EpochSeededCrops(tiny_stereo, (32, 48))
    train_stereo_model(_model(), crops, _edges(), TrainConfig(epochs=1, batch_size=4), checkpoint_path=ckpt, verbose=0)
    with pytest.raises(ValueError, match="different training configuration"):
        train_stereo_model(_model(), crops, _edges(), TrainConfig(epochs=2, batch_size=4, lr=5e-4),
                           checkpoint_path=ckpt, resume=True, verbose=0)
