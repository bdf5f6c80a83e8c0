"""The pieces the stereo pipeline composes: parameter routing, uncertainty strategies, model file."""
import copy
import json

import numpy as np
import pytest
import torch
from sklearn.base import clone

from bayesrisk.pmf import pmf_confidence, pmf_entropy, pmf_moments
from bayesrisk.stereo.pipeline import StereoUncertaintyPipeline


def _pair(ds, i=0):
    s = ds[i]
    return s["left"], s["right"]


# ----------------------------------------------------------------------------- parameter routing
def test_parameters_route_to_the_two_configurations():
    from bayesrisk.stereo.config import PipelineConfig

    pipe = StereoUncertaintyPipeline(max_disp=np.int64(32), n_bins=8, model_params={"dropout": 0.1}, epochs=3,
                                     random_state=5, lr_decay_epochs=[2], device="cpu")
    config = pipe.check_params()
    assert isinstance(config, PipelineConfig)
    net, train = config.network, config.training
    assert (net.max_disp, net.n_bins, net.dropout, net.num_hourglasses) == (32, 8, 0.1, 1)  # preset "small"
    assert type(net.max_disp) is int
    assert (train.epochs, train.seed, train.lr_decay_epochs) == (3, 5, (2,))
    # __init__ and check_params leave the parameters untouched; clone and set_params work
    assert pipe.get_params()["lr_decay_epochs"] == [2] and pipe.get_params()["max_disp"] == 32
    assert clone(pipe).set_params(epochs=4).check_params().training.epochs == 4


@pytest.mark.parametrize("params, match", [
    ({"model_params": {"head": "regression"}}, "pipeline parameter"),
    ({"model_params": {"num_groups": 7}}, "num_groups"),  # GwcNetConfig's own check
    ({"optimizer": "lbfgs"}, "optimizer"),  # TrainConfig's own check
    ({"nuq_max_pixels": 0}, "nuq_max_pixels"),
    ({"crop_size": (30, 32)}, "crop_size"),
    ({"model_uncertainty": "mc_dropout", "mc_samples": 1, "model_params": {"dropout": 0.2}}, "mc_samples"),
    ({"nuq_query_stride": 0}, "nuq_query_stride"),
])
def test_check_params_names_the_bad_parameter(params, match):
    with pytest.raises(ValueError, match=match):
        StereoUncertaintyPipeline(max_disp=16, **params).check_params()


def test_check_params_refuses_a_nuq_without_predict_uncertainty():
    from sklearn.linear_model import Ridge

    with pytest.raises(TypeError, match="nuq must be .*predict_uncertainty"):
        StereoUncertaintyPipeline(nuq=Ridge()).check_params()
    with pytest.raises(TypeError, match="nuq must be"):  # every parameter is checked, used or not (scikit-learn's rule)
        StereoUncertaintyPipeline(nuq=Ridge(), model_uncertainty=None).check_params()


def test_random_state_none_draws_one_seed_per_fit():
    pipe = StereoUncertaintyPipeline()
    assert pipe.random_state is None and getattr(pipe, "seed_", None) is None
    seed = pipe.check_params().training.seed
    assert seed == pipe.seed_ and pipe.check_params().training.seed == seed  # kept until the next fit
    assert StereoUncertaintyPipeline(random_state=7).check_params().training.seed == 7
    with pytest.raises(ValueError, match="random_state must be None or an integer"):
        StereoUncertaintyPipeline(random_state=np.random.RandomState(0)).check_params()


# ----------------------------------------------------------------------------- strategies
def test_data_strategies_are_the_pmf_statistics():
    from bayesrisk.stereo.uncertainty import DATA_UNCERTAINTIES, make_data_uncertainty

    logits = torch.randn(2, 8, 5, 6, generator=torch.Generator().manual_seed(0))
    centers = torch.arange(8) + 0.5
    mean, var = pmf_moments(logits, centers, dim=1)
    expected = {"variance": var, "entropy": pmf_entropy(logits, dim=1), "confidence": 1.0 - pmf_confidence(logits, dim=1)}
    for name, cls in DATA_UNCERTAINTIES.items():
        m, d = make_data_uncertainty(name)(logits, centers)
        assert torch.equal(m, mean) and torch.equal(d, expected[name]), name
        assert cls.is_variance == (name == "variance")
    with pytest.raises(ValueError, match="data_uncertainty"):
        make_data_uncertainty("std")


def test_model_strategies_share_one_interface(tiny_pipeline, tiny_stereo):
    from bayesrisk.stereo.uncertainty import NoModelUncertainty, NUQMaps, make_data_uncertainty, make_model_uncertainty

    lt, rt = (t[None] for t in _pair(tiny_stereo))
    centers = torch.arange(16) + 0.5
    data = make_data_uncertainty("variance")
    with torch.no_grad():  # as in predict
        plain = NoModelUncertainty().maps(tiny_pipeline._forward, lt, rt, data, centers)
        nuq = NUQMaps(tiny_pipeline.nuq_).maps(tiny_pipeline._forward, lt, rt, data, centers)
    assert plain.model is None and nuq.model.shape == (1, 32, 64) and nuq.model.dtype == torch.float64
    assert torch.equal(plain.mean, nuq.mean) and torch.equal(plain.logits, nuq.logits)
    np.testing.assert_array_equal(nuq.model[0].numpy(), tiny_pipeline.predict(*_pair(tiny_stereo)).model_uncertainty)
    with pytest.raises(ValueError, match="fit_uncertainty"):
        NUQMaps(None).maps(tiny_pipeline._forward, lt, rt, data, centers)
    with pytest.raises(ValueError, match="needs dropout"):
        make_model_uncertainty("mc_dropout", dropout=0.0)
    with pytest.raises(ValueError, match="model_uncertainty"):
        make_model_uncertainty("ensemble")


def test_combine_passes_is_the_mixture_of_the_members():
    from bayesrisk.stereo.uncertainty import combine_passes

    g = torch.Generator().manual_seed(1)
    means, datas = [torch.rand(1, 3, 4, generator=g) for _ in range(3)], [torch.rand(1, 3, 4, generator=g) for _ in range(3)]
    probs = [torch.softmax(torch.randn(1, 5, 3, 4, generator=g), 1) for _ in range(3)]
    out = combine_passes(means, datas, sum(probs))
    np.testing.assert_allclose(out.mean, torch.stack(means).mean(0), rtol=1e-6)
    np.testing.assert_allclose(out.model, torch.stack(means).var(0, unbiased=False), rtol=1e-6)
    np.testing.assert_allclose(out.data, torch.stack(datas).mean(0), rtol=1e-6)
    np.testing.assert_allclose(torch.exp(out.logits), sum(probs) / 3, rtol=1e-6)


# ----------------------------------------------------------------------------- the training record
def test_one_training_record_under_three_names(tiny_pipeline, tmp_path):
    pipe = copy.copy(tiny_pipeline)
    assert pipe.training_data_ == pipe.train_data_ and pipe.training_data_["dataset"] == "SyntheticStereo"
    assert pipe.training_info_ is None
    pipe.training_info_ = {"recipe": {"name": "r"}, "epochs_trained": 2}
    assert pipe.training_data_ == {**pipe.train_data_, "recipe": {"name": "r"}, "epochs_trained": 2}
    back = StereoUncertaintyPipeline.load(pipe.save(tmp_path / "m.bayesrisk"))
    assert back.training_data_ == pipe.training_data_
    assert back.training_info_ == {"recipe": {"name": "r"}, "epochs_trained": 2}
    back.train_data_ = None  # removing one part keeps the other
    assert back.training_data_ == {"recipe": {"name": "r"}, "epochs_trained": 2}
    assert getattr(StereoUncertaintyPipeline(), "train_data_", "unset") == "unset"  # not fitted: no attribute


def test_a_file_without_the_training_record_is_refused(tiny_pipeline, tmp_path):
    """Files hold one training record, ``training_data``; the two records of early development
    (``train_data`` + ``training_info``) are no layout any user has, so no translation."""
    from bayesrisk.persistence import load_checked, save_checked
    from bayesrisk.stereo.model_file import PIPELINE_KIND

    payload = load_checked(tiny_pipeline.save(tmp_path / "new.bayesrisk"), kind=PIPELINE_KIND)
    payload.pop("_library_version")
    del payload["training_data"]
    payload["train_data"] = json.dumps({"dataset": "X", "names": None})
    path = save_checked(payload, tmp_path / "old.bayesrisk", kind=PIPELINE_KIND)
    with pytest.raises(ValueError, match="'training_data' is missing"):
        StereoUncertaintyPipeline.load(path)


def test_the_shipped_file_holds_one_record():
    from bayesrisk.persistence import load_checked
    from bayesrisk.stereo.model_file import PIPELINE_KIND, pretrained_path

    payload = load_checked(pretrained_path("real-v1"), kind=PIPELINE_KIND)
    pipe = StereoUncertaintyPipeline.pretrained()
    # its overlap part (dataset, names) is null, its provenance is the record
    assert "train_data" not in payload and "training_info" not in payload
    assert pipe.training_data_ == json.loads(payload["training_data"])
    assert pipe.train_data_ is None and pipe.training_info_["recipe"]["name"] == "real-v1"
