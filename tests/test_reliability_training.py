"""Issue 13, pipeline and training: every image a step uses is checked before training,
resume refuses a changed configuration, malformed model payloads are named, empty batches."""
import json

import numpy as np
import pytest
import torch

from bayesrisk.persistence import load_checked, save_checked
from bayesrisk.stereo import StereoUncertaintyPipeline, SyntheticStereo
from bayesrisk.stereo.training import TrainConfig, resume_state, train_stereo_model

pytestmark = pytest.mark.filterwarnings("ignore:the .*-th neighbour still has")


class _Edited(torch.utils.data.Dataset):
    """SyntheticStereo 64x96 (max_disp 32) samples with ``fn(index, sample)`` applied; counts reads."""

    def __init__(self, fn=None, n=2):
        self.base, self.fn, self.n, self.reads = SyntheticStereo(n, height=64, width=96, max_disp=32, seed=0), fn, n, 0

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        self.reads += 1
        s = {k: (v.clone() if torch.is_tensor(v) else v) for k, v in self.base[i].items()}
        return s if self.fn is None else self.fn(i, s)


def _corner_1000(i, s):
    if i == 1:
        s["disparity"][-2:, -2:] = 1000.0
        s["valid"][-2:, -2:] = True
    return s


def _pipe(**kw):
    params = dict(max_disp=32, epochs=1, batch_size=2, crop_size=(32, 48), nuq_pixels_per_image=20, verbose=0)
    params.update(kw)
    return StereoUncertaintyPipeline(**params)


def _no_training(monkeypatch):
    import bayesrisk.stereo.pipeline as pl

    def boom(*a, **k):
        raise AssertionError("training started before the data was checked")
    monkeypatch.setattr(pl, "train_stereo_model", boom)


# --------------------------------------------------------------------------- item 2
def test_out_of_range_gt_outside_the_crops_is_refused_before_training(monkeypatch):
    _no_training(monkeypatch)
    with pytest.raises(ValueError, match=r"dataset sample .*: disparity has 4 values >= max_disp=32"):
        _pipe().fit(_Edited(_corner_1000))


def test_bad_nuq_dataset_is_refused_before_training(monkeypatch):
    _no_training(monkeypatch)
    with pytest.raises(ValueError, match=r"nuq_dataset sample .*: disparity has 4 values >= max_disp"):
        _pipe().fit(_Edited(), nuq_dataset=_Edited(_corner_1000))
    nan_image = _Edited(lambda i, s: (s["right"].__setitem__((0, 3, 3), float("nan")), s)[1])
    with pytest.raises(ValueError, match=r"nuq_dataset sample .*: the right image contains NaN"):
        _pipe().fit(_Edited(), nuq_dataset=nan_image)


def test_no_valid_gt_anywhere_is_refused_before_training(monkeypatch):
    _no_training(monkeypatch)

    def none_valid(i, s):
        s["valid"][:] = False
        return s
    with pytest.raises(ValueError, match=r"no valid ground-truth pixels in the dataset"):
        _pipe().fit(_Edited(none_valid))


def test_nan_gt_at_invalid_pixels_fits():
    """NaN where valid is False is the documented way to mark unknown ground truth."""
    def nan_unknown(i, s):
        s["disparity"][:5] = float("nan")
        s["valid"][:5] = False
        return s
    pipe = _pipe(crop_size=None, max_disp=32).fit(_Edited(nan_unknown))
    assert np.isfinite(pipe.nuq_train_targets_).all() and len(pipe.nuq_train_targets_) > 0


# --------------------------------------------------------------------------- item 15
def test_predict_with_zero_pairs_is_refused(tiny_pipeline):
    empty = torch.zeros(0, 3, 32, 64)
    with pytest.raises(ValueError, match=r"left holds no images \(a batch of 0"):
        tiny_pipeline.predict(empty, empty)


# --------------------------------------------------------------------------- weight_decay
@pytest.mark.parametrize("wd", [float("inf"), float("nan"), -1.0])
def test_weight_decay_must_be_finite(wd):
    with pytest.raises(ValueError, match="weight_decay must be a finite number >= 0"):
        TrainConfig(weight_decay=wd)


# --------------------------------------------------------------------------- item 1 (unit level)
def _resume_with(tmp_path, saved_cfg, now_cfg, saved_extra, now_extra, history=None):
    model = torch.nn.Linear(2, 2)
    opt = torch.optim.Adam(model.parameters())
    path = tmp_path / "checkpoint.bayesrisk"
    done = len(history) if history is not None else 1
    save_checked({"model": model.state_dict(), "optimizer": opt.state_dict(), "epoch": done - 1,
                  "history": history if history is not None else [{"epoch": 0, "tsud": False}],
                  "train_config": saved_cfg.to_dict(), "extra": saved_extra},
                 path, kind="stereo-checkpoint", overwrite=True)
    return resume_state(path, True, now_cfg, model, opt, "cpu", now_extra)


def test_resume_names_every_changed_field(tmp_path):
    cfg = TrainConfig(epochs=3, seed=1, tsud_quantile=None)
    extra = {"model_config": {"max_disp": 32, "n_bins": None}, "crop_size": [64, 128]}
    with pytest.raises(ValueError) as err:
        _resume_with(tmp_path, cfg, TrainConfig(epochs=3, seed=2, tsud_quantile=None),
                     extra, {"model_config": {"max_disp": 48, "n_bins": None}, "crop_size": [32, 64]})
    text = str(err.value)
    assert "model_config.max_disp: checkpoint 32, now 48" in text
    assert "crop_size: checkpoint [64, 128], now [32, 64]" in text and "seed: checkpoint 1, now 2" in text


def test_resume_may_extend_epochs_but_not_move_tsud_or_shrink(tmp_path):
    extra = {"model_config": {"max_disp": 32}}
    base = TrainConfig(epochs=2, tsud_quantile=None)
    history, start = _resume_with(tmp_path, base, TrainConfig(epochs=5, tsud_quantile=None), extra, extra)
    assert start == 1 and len(history) == 1
    # TSUD: epochs=4 with tsud_start 0.5 starts TSUD at epoch 2; the two epochs done followed epochs=2 (TSUD at 1)
    tsud = TrainConfig(epochs=2, tsud_start=0.5)
    done = [{"epoch": 0, "tsud": False}, {"epoch": 1, "tsud": True}]
    with pytest.raises(ValueError, match=r"epochs: with epochs=4 TSUD would start at epoch 2"):
        _resume_with(tmp_path, tsud, TrainConfig(epochs=4, tsud_start=0.5), extra, extra, done)
    with pytest.raises(ValueError, match=r"the checkpoint has 2 epochs trained, more than the 1 asked for"):
        _resume_with(tmp_path, base, TrainConfig(epochs=1, tsud_quantile=None), extra, extra,
                     [{"epoch": 0, "tsud": False}, {"epoch": 1, "tsud": False}])


def test_resume_may_reschedule_future_epochs_only(tmp_path):
    """A continuation may add decay milestones and keep the TSUD start by a new tsud_start, as
    long as every trained epoch keeps its learning rate and TSUD use."""
    extra = {"model_config": {"max_disp": 32}}
    done = [{"epoch": e, "tsud": e >= 1} for e in range(3)]
    saved = TrainConfig(epochs=3, lr_decay_epochs=(2,), tsud_start=0.2)
    longer = TrainConfig(epochs=10, lr_decay_epochs=(2, 7), tsud_start=0.1)  # TSUD still from epoch 1
    history, start = _resume_with(tmp_path, saved, longer, extra, extra, done)
    assert start == 3 and len(history) == 3
    with pytest.raises(ValueError, match=r"lr_decay_epochs: checkpoint \[2\], now \[1, 7\] changes the learning "
                                         r"rate of trained epoch\(s\) \[2\]"):
        _resume_with(tmp_path, saved, TrainConfig(epochs=10, lr_decay_epochs=(1, 7), tsud_start=0.1),
                     extra, extra, done)
    with pytest.raises(ValueError, match=r"TSUD would start at epoch 5"):
        _resume_with(tmp_path, saved, TrainConfig(epochs=10, lr_decay_epochs=(2,), tsud_start=0.5),
                     extra, extra, done)


def test_pipeline_resume_refuses_other_bins_crop_or_dataset(tmp_path):
    ckpt = tmp_path / "checkpoint.bayesrisk"
    data = SyntheticStereo(2, height=32, width=64, max_disp=16, seed=0, with_occluded=False)
    kw = dict(max_disp=16, epochs=1, crop_size=None, nuq_pixels_per_image=10, verbose=0)
    StereoUncertaintyPipeline(**kw).fit(data, checkpoint_path=ckpt)
    other = [(dict(kw, n_bins=8), "model_config.n_bins"), (dict(kw, max_disp=32), "model_config.max_disp"),
             (dict(kw, crop_size=(32, 32)), "crop_size")]
    for params, field in other:
        with pytest.raises(ValueError, match=rf"different training configuration.*{field}"):
            StereoUncertaintyPipeline(**params).fit(data, checkpoint_path=ckpt, resume=True)
    bigger = SyntheticStereo(3, height=32, width=64, max_disp=16, seed=0, with_occluded=False)
    with pytest.raises(ValueError, match=r"dataset.n: checkpoint 2, now 3"):
        StereoUncertaintyPipeline(**kw).fit(bigger, checkpoint_path=ckpt, resume=True)
    more = StereoUncertaintyPipeline(**dict(kw, epochs=2)).fit(data, checkpoint_path=ckpt, resume=True)
    assert [h["epoch"] for h in more.history_] == [0, 1]  # a longer continuation is allowed


# --------------------------------------------------------------------------- item 13
@pytest.fixture(scope="module")
def model_payload(tiny_pipeline, tmp_path_factory):
    path = tiny_pipeline.save(tmp_path_factory.mktemp("m") / "m.bayesrisk")
    payload = load_checked(path, kind="stereo-pipeline")
    payload.pop("_library_version")
    return payload


def _edit(payload, **changes):
    out = dict(payload)
    for key, value in changes.items():
        if value is None:
            out.pop(key)
        else:
            out[key] = value
    return out


@pytest.mark.parametrize("changes, match", [
    ({"pipeline_params": json.dumps([1, 2])}, r"'pipeline_params' must hold a JSON object, got list"),
    ({"pipeline_params": None}, r"'pipeline_params' is missing"),
    ({"pipeline_params": "{not json"}, r"'pipeline_params' is not valid JSON"),
    ({"pipeline_params": json.dumps({"max_disp": 16, "colour": 1})}, r"'pipeline_params' has parameters this bayesrisk does not know: \['colour'\]"),
    ({"model_config": json.dumps({"max_disp": 16, "bogus": 2})}, r"'model_config' is not a valid model configuration"),
    ({"history": json.dumps({"a": 1})}, r"'history' must hold a JSON list"),
    ({"state_dict": [1, 2]}, r"'state_dict' must be a dict of named tensors"),
    ({"bin_edges": None}, r"'bin_edges' must be a 1-D tensor"),
    ({"nuq_params": json.dumps({"bandwith": 1})}, r"'nuq_params' has .*does not know: \['bandwith'\]"),
    ({"nuq_X": torch.zeros(3, 2)}, r"'nuq_X' must be \(n, E\) with nuq_y"),
])
def test_malformed_payload_is_named(model_payload, tmp_path, changes, match):
    from bayesrisk.stereo import StereoUncertaintyPipeline

    p = save_checked(_edit(model_payload, **changes), tmp_path / "bad.bayesrisk", kind="stereo-pipeline")
    with pytest.raises(ValueError, match=r"bad\.bayesrisk: malformed stereo-pipeline file: " + match):
        StereoUncertaintyPipeline.load(p)


def test_weights_of_another_size_are_named(model_payload, tmp_path):
    from bayesrisk.stereo import StereoUncertaintyPipeline

    sd = dict(model_payload["state_dict"])
    key = next(k for k, v in sd.items() if v.ndim >= 2)
    sd[key] = torch.zeros(1, 1)
    p = save_checked(_edit(model_payload, state_dict=sd), tmp_path / "bad.bayesrisk", kind="stereo-pipeline")
    with pytest.raises(ValueError, match=r"bad\.bayesrisk: the stored weights do not fit the stored model"):
        StereoUncertaintyPipeline.load(p)


def test_training_scenes_are_saved_with_the_model(tiny_pipeline, tmp_path):
    from bayesrisk.stereo import StereoUncertaintyPipeline

    assert tiny_pipeline.training_data_["dataset"] == "SyntheticStereo"
    back = StereoUncertaintyPipeline.load(tiny_pipeline.save(tmp_path / "m.bayesrisk"))
    assert back.training_data_ == tiny_pipeline.training_data_


def test_training_without_resume_support_still_trains_from_scratch(tmp_path):
    """train_stereo_model with resume=True but no checkpoint yet starts at epoch 0."""
    model = torch.nn.Conv2d(3, 1, 1)
    assert resume_state(tmp_path / "none.bayesrisk", True, TrainConfig(), model,
                        torch.optim.Adam(model.parameters()), "cpu", {}) == ([], 0)
    assert callable(train_stereo_model)
