"""The stereo model file (bayesrisk.stereo.model_file): a payload that does not match the schema is
refused naming the entry, weights of another size are named."""
import json

import pytest
import torch

from bayesrisk.persistence import load_checked, save_checked
from bayesrisk.stereo.training import TrainConfig, resume_state, train_stereo_model

pytestmark = pytest.mark.filterwarnings("ignore:the .*-th neighbour still has")


# --------------------------------------------------------------------------- malformed model payloads are named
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
    ({"calibration": json.dumps({"data_scale": 1.0, "model_scale": 0.0, "score_exponent": 3}),
      "calibration_scores": torch.ones(4)}, r"'calibration' has a bad 'score_exponent': score_exponent must be a number in \(0, 2\]"),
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


# --------------------------------------------------------------------------- the stored NUQ state (no refit at load)
@pytest.fixture(scope="module")
def ivf_pipeline(tiny_pipeline):
    import copy

    from bayesrisk.nuq import NUQKernelRegressor

    pipe = copy.deepcopy(tiny_pipeline)
    return pipe.refit_nuq(NUQKernelRegressor(algorithm="torch-ivf"))


def test_stored_nuq_state_loads_without_refit_and_predicts_the_same(ivf_pipeline, tmp_path, monkeypatch):
    import numpy as np

    from bayesrisk.neighbors import TorchIVF
    from bayesrisk.nuq import NUQKernelRegressor
    from bayesrisk.stereo import StereoUncertaintyPipeline

    path = ivf_pipeline.save(tmp_path / "m.bayesrisk")
    payload = load_checked(path, kind="stereo-pipeline")
    assert "slots" in payload["nuq_state"] and json.loads(payload["nuq_state"]["meta"])["version"] == 1
    rebuilt = StereoUncertaintyPipeline.load(save_checked(_edit(payload, nuq_state=None, _library_version=None),
                                                          tmp_path / "old.bayesrisk", kind="stereo-pipeline"))
    with monkeypatch.context() as m:
        m.setattr(NUQKernelRegressor, "_knn_factor", lambda self: pytest.fail("the bandwidth search ran at load"))
        m.setattr(TorchIVF, "_kmeans", lambda self, *a: pytest.fail("the k-means ran at load"))
        stored = StereoUncertaintyPipeline.load(path)
    np.testing.assert_array_equal(stored.nuq_.neighbors_._slots, ivf_pipeline.nuq_.neighbors_._slots)
    rng = np.random.default_rng(0)
    left = rng.uniform(size=(32, 48, 3)).astype(np.float32)
    right = np.roll(left, -2, axis=1)
    ref, a, b = (p.predict(left, right) for p in (ivf_pipeline, stored, rebuilt))
    np.testing.assert_array_equal(a.model_uncertainty, ref.model_uncertainty)   # the saved estimator exactly
    np.testing.assert_array_equal(a.disparity, ref.disparity)
    # the old file (no nuq_state) refits the same seeded index; numpy's std may differ in the
    # last bit with the memory alignment of the embeddings, hence not bit for bit
    np.testing.assert_allclose(b.model_uncertainty, ref.model_uncertainty, rtol=1e-10)
    np.testing.assert_array_equal(b.disparity, ref.disparity)


def test_nuq_state_of_another_version_refits_and_a_broken_one_is_named(ivf_pipeline, tmp_path):
    import numpy as np

    from bayesrisk.stereo import StereoUncertaintyPipeline

    payload = load_checked(ivf_pipeline.save(tmp_path / "m.bayesrisk"), kind="stereo-pipeline")
    payload.pop("_library_version")
    state = payload["nuq_state"]
    newer = dict(state, meta=json.dumps(dict(json.loads(state["meta"]), version=2)))
    p = save_checked(_edit(payload, nuq_state=newer), tmp_path / "newer.bayesrisk", kind="stereo-pipeline")
    np.testing.assert_allclose(StereoUncertaintyPipeline.load(p).nuq_.bandwidth_, ivf_pipeline.nuq_.bandwidth_,
                               rtol=1e-12)
    slots = state["slots"].clone()
    slots[0, 0] = slots[0, 1]
    for name, broken, match in [("dup", dict(state, slots=slots), r"'nuq_state' does not fit the stored NUQ"),
                                ("meta", dict(state, meta="{no"), r"'nuq_state' has a 'meta' that is not valid JSON"),
                                ("bw", dict(state, rule_scale=state["rule_scale"] * 2), r"fitted on other data")]:
        p = save_checked(_edit(payload, nuq_state=broken), tmp_path / f"{name}.bayesrisk", kind="stereo-pipeline")
        with pytest.raises(ValueError, match=r"malformed stereo-pipeline file: .*" + match):
            StereoUncertaintyPipeline.load(p)
