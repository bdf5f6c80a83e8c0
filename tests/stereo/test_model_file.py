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
