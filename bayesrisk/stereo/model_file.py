"""The stereo pipeline's model file: payload build, schema check, load and save.

A model file is one checked file (:mod:`bayesrisk.persistence`, kind ``PIPELINE_KIND``,
``torch.load(weights_only=True)``) holding a payload dict:

- ``pipeline_params`` (JSON: ``get_params()`` without ``nuq``), ``model_config`` (JSON:
  :class:`GwcNetConfig`), ``state_dict`` (tensors), ``bin_edges`` (K + 1,), ``history`` (JSON list);
- with a fitted NUQ: ``nuq_class``, ``nuq_params`` (JSON), ``nuq_X`` (n, E) (float16 when
  projected: exact by construction), ``nuq_y`` (n,), and ``embedding_projection`` (tensors
  ``mean``, ``components``) with ``nuq_components``;
- with a fitted :class:`~bayesrisk.nuq.NUQKernelRegressor`
  ``nuq_state``: what its fit computed beyond the stored embeddings, so that a load does not
  search the bandwidth and build the neighbour index again: ``meta`` (JSON: ``version``
  :data:`NUQ_STATE_VERSION`, ``knn_factor``, ``index`` = the backend's index-state version and
  name or null), ``rule_scale`` (E,) float64 (NUQ's bandwidth before the "knn" factor) and,
  for a ``TorchIVF`` index, ``slots`` (n_cells, slot) int32 (its k-means cells). Files without it (older ones) refit NUQ at load
  as before; a file with a ``nuq_state`` of another version refits too;
- with a calibration: ``calibration`` (JSON, without the scores) and ``calibration_scores``;
- ``training_data`` (JSON or null): the record of what the network was trained on (below).

The training record (``training_data_``) is one dict. ``dataset`` (class name) and ``names``
(item names or None) are set by ``fit`` and let ``bayesrisk evaluate`` refuse evaluation pairs
that were trained on (:data:`OVERLAP_KEYS`); a model trained by a recipe adds its provenance
(``recipe``, ``data`` with the scenes of every split, ``epochs_trained``, commits, ...;
docs/pretrained.md).
"""
from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import torch
from sklearn.base import clone

from .. import __version__
from ..nuq import NUQKernelRegressor, TruncationWarning
from .._validation import check_device
from ..persistence import load_checked, save_checked
from .calibration import calibration_record, check_score_exponent
from .models.gwcnet import GwcNet, GwcNetConfig

__all__ = ["PIPELINE_KIND", "PRETRAINED_DIR", "DEFAULT_PRETRAINED", "OVERLAP_KEYS", "training_record",
           "split_record", "join_record", "record_part", "build_payload", "check_payload", "save_pipeline",
           "load_pipeline", "pretrained_path", "pipeline_from_checkpoint"]

PIPELINE_KIND = "stereo-pipeline"
#: Folder of the shipped pretrained models (``<name>.bayesrisk``; docs/pretrained.md).
PRETRAINED_DIR = Path(__file__).resolve().parent / "data" / "pretrained"
#: The model :meth:`StereoUncertaintyPipeline.pretrained` loads by default.
DEFAULT_PRETRAINED = "real-v1"
#: Keys of the training record that name the training pairs (the evaluation-overlap check).
OVERLAP_KEYS = ("dataset", "names")
#: Layout version of the payload's ``nuq_state`` (module doc).
NUQ_STATE_VERSION = 1
#: Fitted attributes a pipeline without a fitted NUQ or calibration has set to None.
_EMPTY_STAGES = ("nuq_", "nuq_train_embeddings_", "nuq_train_targets_", "nuq_search_", "embedding_projection_",
                 "calibration_", "other_calibrations_")


# ------------------------------------------------------------------------------ training record
def training_record(dataset) -> dict:
    """The record ``fit`` keeps of its training ``dataset``: class name and item names (or None)."""
    names = getattr(dataset, "names", None)
    return {"dataset": type(dataset).__name__,
            "names": [str(n) for n in names] if isinstance(names, (list, tuple)) else None}


def split_record(record):
    """(overlap part, provenance part) of a training record, each a dict or None."""
    if record is None:
        return None, None
    overlap = {k: v for k, v in record.items() if k in OVERLAP_KEYS}
    provenance = {k: v for k, v in record.items() if k not in OVERLAP_KEYS}
    return overlap or None, provenance or None


def join_record(overlap, provenance):
    """Inverse of :func:`split_record` (None when both parts are None or empty)."""
    return {**(provenance or {}), **(overlap or {})} or None


def record_part(index: int, doc: str) -> property:
    """A read-write property for one part of a pipeline's ``training_data_`` (0: overlap, 1: provenance)."""
    def get(pipe):
        return split_record(pipe.training_data_)[index]

    def put(pipe, value):
        parts = list(split_record(getattr(pipe, "training_data_", None)))
        parts[index] = value
        pipe.training_data_ = join_record(*parts)

    return property(get, put, doc=doc)


# ------------------------------------------------------------------------------ payload
def _numpy_scalar(value):
    """``json.dumps`` fallback: numpy scalars (``GridSearchCV.best_params_`` holds them) as
    Python numbers; anything else stays an error."""
    if isinstance(value, np.generic) and value.ndim == 0 and value.dtype.kind in "biuf":
        return value.item()
    raise TypeError(f"Object of type {type(value).__name__} is not JSON serializable")


def build_payload(pipe) -> dict:
    """The payload of a fitted pipeline (module doc)."""
    params = pipe.get_params(deep=False)
    params.pop("nuq")
    nuq_params = pipe.nuq_.get_params(deep=False) if pipe.nuq_ is not None else {}
    for name, value in list(nuq_params.items()):
        if isinstance(value, np.ndarray):
            nuq_params[name] = value.tolist()
    try:
        params_json, nuq_json = json.dumps(params, default=_numpy_scalar), json.dumps(nuq_params, default=_numpy_scalar)
    except TypeError as exc:
        raise TypeError(f"cannot save: a parameter is not a plain value ({exc}); callables and custom "
                        "neighbour objects cannot be stored without pickle") from exc
    payload = {
        "pipeline_params": params_json,
        "model_config": json.dumps(pipe.model_config_.to_dict()),
        "state_dict": {k: v.detach().cpu() for k, v in pipe.model_.state_dict().items()},
        "bin_edges": torch.from_numpy(pipe.bin_edges_),
        "history": json.dumps(pipe.history_),
        "training_data": json.dumps(getattr(pipe, "training_data_", None)),
    }
    if pipe.nuq_ is not None:
        projection = getattr(pipe, "embedding_projection_", None)
        X = np.ascontiguousarray(pipe.nuq_train_embeddings_)
        payload.update({
            "nuq_class": type(pipe.nuq_).__name__,
            "nuq_params": nuq_json,
            # projected embeddings are float16-exact by construction: stored losslessly in half
            "nuq_X": torch.from_numpy(X.astype(np.float16) if projection is not None else X),
            "nuq_y": torch.from_numpy(np.ascontiguousarray(pipe.nuq_train_targets_)),
        })
        if projection is not None:
            payload["embedding_projection"] = {k: torch.from_numpy(v) for k, v in projection.items()}
        state = _nuq_state(pipe.nuq_)
        if state is not None:
            payload["nuq_state"] = state
    calibration = getattr(pipe, "calibration_", None)
    if calibration is not None:
        payload["calibration"] = json.dumps(calibration_record(calibration))
        payload["calibration_scores"] = torch.from_numpy(calibration["scores"])
    others = getattr(pipe, "other_calibrations_", None)
    if others:
        payload["other_calibrations"] = json.dumps([calibration_record(c) for c in others])
        payload["other_calibration_scores"] = [torch.from_numpy(c["scores"]) for c in others]
    return payload


def _nuq_state(nuq):
    """The payload's ``nuq_state`` of a fitted NUQ (None for another estimator)."""
    if not isinstance(nuq, NUQKernelRegressor):
        return None
    state = nuq._fit_state()
    if state is None:
        return None
    index = state["index"]
    meta = {"version": NUQ_STATE_VERSION, "fit_state_version": state["version"], "knn_factor": state["knn_factor"],
            "index": None if index is None else {k: v for k, v in index.items() if k != "slots"}}
    out = {"meta": json.dumps(meta), "rule_scale": torch.from_numpy(state["rule_scale"])}
    if index is not None:
        out["slots"] = torch.from_numpy(np.ascontiguousarray(index["slots"], dtype=np.int32))
    return out


def _check_nuq_state(entry, bad):
    """The decoded ``nuq_state`` entry (a fit state for ``NUQKernelRegressor._fit``), or None
    for a version this bayesrisk does not know (the NUQ is then refitted)."""
    if not isinstance(entry, dict) or not isinstance(entry.get("meta"), str):
        raise bad("nuq_state", "must be a dict with a JSON string 'meta'")
    try:
        meta = json.loads(entry["meta"])
    except json.JSONDecodeError as exc:
        raise bad("nuq_state", f"has a 'meta' that is not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise bad("nuq_state", "must hold a JSON object in 'meta'")
    if meta.get("version") != NUQ_STATE_VERSION or meta.get("fit_state_version") != NUQKernelRegressor.FIT_STATE_VERSION:
        return None
    rule_scale = entry.get("rule_scale")
    if not torch.is_tensor(rule_scale) or rule_scale.ndim != 1:
        raise bad("nuq_state", "needs a 1-D tensor 'rule_scale'")
    index = meta.get("index")
    if index is not None:
        if not isinstance(index, dict) or not torch.is_tensor(entry.get("slots")) or entry["slots"].ndim != 2:
            raise bad("nuq_state", "with an index needs an object 'index' and a 2-D tensor 'slots'")
        index = dict(index, slots=entry["slots"].numpy())
    return {"version": meta["fit_state_version"], "knn_factor": meta.get("knn_factor"),
            "rule_scale": rule_scale.numpy().astype(np.float64), "index": index}


def _restore_nuq(nuq, X, y, state, path):
    """``nuq`` fitted on X, y: from the stored ``state`` when there is one (no bandwidth
    search, no index build), else refitted as files before ``nuq_state`` are."""
    with warnings.catch_warnings():
        # the truncation diagnostic was reported when the pipeline was fitted; a
        # load only rebuilds the same index, so it does not repeat the warning
        warnings.simplefilter("ignore", TruncationWarning)
        if state is None:
            return clone(nuq).fit(X, y)
        try:
            return clone(nuq)._fit(X, y, state=state)
        except ValueError as exc:
            raise ValueError(f"{path}: malformed stereo-pipeline file: 'nuq_state' does not fit the stored "
                             f"NUQ embeddings ({exc})") from None


def check_payload(payload: dict, path, cls) -> None:
    """Validate the schema of a stereo-pipeline payload, naming the file and the bad entry.

    A file with a valid checksum can still hold a payload another program wrote: every entry
    :func:`load_pipeline` reads is checked for presence and type, and the JSON ones are
    decoded and checked (parameters known to ``cls``, model configuration accepted by
    :class:`GwcNetConfig`) before anything is built.
    """
    def bad(key, what):
        return ValueError(f"{path}: malformed stereo-pipeline file: {key!r} {what}")

    def json_entry(key, kind, required=True):
        if key not in payload:
            if required:
                raise bad(key, "is missing")
            return None
        if not isinstance(payload[key], str):
            raise bad(key, f"must be a JSON string, got {type(payload[key]).__name__}")
        try:
            value = json.loads(payload[key])
        except json.JSONDecodeError as exc:
            raise bad(key, f"is not valid JSON ({exc})") from None
        if not isinstance(value, kind):
            expected = {dict: "object", list: "list"}.get(kind, "object or null")
            raise bad(key, f"must hold a JSON {expected}, got {type(value).__name__}")
        return value

    params = json_entry("pipeline_params", dict)
    unknown = sorted(set(params) - set(cls().get_params(deep=False)))
    if unknown:
        raise bad("pipeline_params", f"has parameters this bayesrisk does not know: {unknown}")
    try:
        GwcNetConfig.from_dict(json_entry("model_config", dict))
    except (TypeError, ValueError) as exc:
        raise bad("model_config", f"is not a valid model configuration ({exc})") from None
    json_entry("history", list)
    if not isinstance(payload.get("state_dict"), dict) or not all(
            isinstance(k, str) and torch.is_tensor(v) for k, v in payload["state_dict"].items()):
        raise bad("state_dict", "must be a dict of named tensors")
    if not torch.is_tensor(payload.get("bin_edges")) or payload["bin_edges"].ndim != 1:
        raise bad("bin_edges", "must be a 1-D tensor")
    if "nuq_params" in payload:
        nuq_params = json_entry("nuq_params", dict)
        unknown = sorted(set(nuq_params) - set(NUQKernelRegressor().get_params(deep=False)))
        if unknown:
            raise bad("nuq_params", f"has parameters this bayesrisk does not know: {unknown}")
        for key in ("nuq_X", "nuq_y"):
            if not torch.is_tensor(payload.get(key)):
                raise bad(key, "must be a tensor")
        if payload["nuq_X"].ndim != 2 or payload["nuq_y"].ndim != 1 or len(payload["nuq_X"]) != len(payload["nuq_y"]):
            raise bad("nuq_X", f"must be (n, E) with nuq_y (n,), got {tuple(payload['nuq_X'].shape)} and "
                               f"{tuple(payload['nuq_y'].shape)}")
    if "nuq_state" in payload:
        if "nuq_params" not in payload:
            raise bad("nuq_state", "is present without a fitted NUQ ('nuq_params')")
        _check_nuq_state(payload["nuq_state"], bad)
    record = json_entry("training_data", (dict, type(None)))
    if record is not None and not isinstance(record.get("names", []) or [], list):
        raise bad("training_data", "names must be a list")
    calibration = json_entry("calibration", dict, required=False)
    if calibration is not None:
        _check_calibration(calibration, payload.get("calibration_scores"), "calibration", bad)
    others = json_entry("other_calibrations", list, required=False)
    if others is not None:
        scores = payload.get("other_calibration_scores")
        if not isinstance(scores, list) or len(scores) != len(others):
            raise bad("other_calibration_scores", "must be a list of one 1-D tensor per other calibration")
        for other, other_scores in zip(others, scores):
            if not isinstance(other, dict):
                raise bad("other_calibrations", "must be a list of dicts")
            _check_calibration(other, other_scores, "other_calibrations", bad)
    projection = payload.get("embedding_projection")
    if projection is not None:
        if not isinstance(projection, dict) or not all(torch.is_tensor(projection.get(k)) for k in ("mean", "components")):
            raise bad("embedding_projection", "must hold tensors 'mean' and 'components'")
        if "nuq_X" in payload and projection["components"].shape[0] != payload["nuq_X"].shape[1]:
            raise bad("embedding_projection", f"has {projection['components'].shape[0]} components but nuq_X has "
                                              f"{payload['nuq_X'].shape[1]} columns")


def _check_calibration(calibration: dict, scores, key: str, bad) -> None:
    """Raise ``bad(key, ...)`` unless ``calibration`` (a JSON dict) and its ``scores`` are well formed."""
    for name in ("data_scale", "model_scale"):
        if not isinstance(calibration.get(name), (int, float)) or not calibration[name] >= 0:
            raise bad(key, f"needs a non-negative number {name!r}")
    scales, names = calibration.get("model_scales", []), calibration.get("model_parts", [])
    if not (isinstance(scales, list) and isinstance(names, list)
            and all(isinstance(v, (int, float)) and v >= 0 for v in scales)
            and all(isinstance(v, str) for v in names) and len(scales) in (len(names), 0)):
        raise bad(key, "needs 'model_parts' (names) and 'model_scales' (one non-negative number "
                       "each) as lists of one length")
    try:
        check_score_exponent(calibration.get("score_exponent", 0.5))
    except ValueError as err:
        raise bad(key, f"has a bad 'score_exponent': {err}") from None
    if not torch.is_tensor(scores) or scores.ndim != 1:
        raise bad(f"{key} scores" if key != "calibration" else "calibration_scores", "must be a 1-D tensor")


# ------------------------------------------------------------------------------ save, load
def save_pipeline(pipe, path, *, overwrite=False) -> Path:
    """Write :func:`build_payload` of ``pipe`` to one checked file (atomic)."""
    return save_checked(build_payload(pipe), path, kind=PIPELINE_KIND, overwrite=overwrite)


def _network(config: GwcNetConfig, state_dict, path) -> GwcNet:
    model = GwcNet(config)
    try:
        model.load_state_dict(state_dict)
    except RuntimeError as exc:  # missing/unexpected keys, size mismatch
        raise ValueError(f"{path}: the stored weights do not fit the stored model configuration: "
                         f"{str(exc).splitlines()[0]} ...") from None
    return model.eval()


def load_pipeline(cls, path, *, device=None):
    """The ``cls`` pipeline written to ``path`` by :func:`save_pipeline`."""
    if device is not None:
        check_device(device)  # before the file is read: an unavailable device is named up front
    payload = load_checked(path, kind=PIPELINE_KIND)
    check_payload(payload, path, cls)
    if payload.get("nuq_class", "NUQKernelRegressor") != "NUQKernelRegressor":
        raise ValueError(f"{path}: unsupported model-uncertainty estimator {payload['nuq_class']!r}")
    params = json.loads(payload["pipeline_params"])
    if device is not None:
        params["device"] = device
    for key in ("crop_size", "lr_decay_epochs"):
        if isinstance(params.get(key), list):
            params[key] = tuple(params[key])
    nuq = NUQKernelRegressor(**json.loads(payload["nuq_params"])) if "nuq_params" in payload else None
    pipe = cls(**params, nuq=nuq)
    config = GwcNetConfig.from_dict(json.loads(payload["model_config"]))
    pipe.model_ = _network(config, payload["state_dict"], path)
    pipe.model_config_ = config
    pipe.bin_edges_ = payload["bin_edges"].numpy().astype(np.float64)
    # files written before n_bins/bin_spacing existed have neither (defaults: K = max_disp, uniform)
    expected = config.bin_edges()
    if pipe.bin_edges_.shape != expected.shape or not np.allclose(pipe.bin_edges_, expected, rtol=1e-9, atol=1e-9):
        raise ValueError(f"{path}: the stored bin edges do not match the model configuration "
                         f"(n_bins={config.n_bins}, bin_spacing={config.bin_spacing!r})")
    for name in _EMPTY_STAGES:
        setattr(pipe, name, None)
    if "embedding_projection" in payload:
        pipe.embedding_projection_ = {k: v.numpy().astype(np.float32) for k, v in payload["embedding_projection"].items()}
    if nuq is not None:
        pipe.nuq_train_embeddings_ = payload["nuq_X"].numpy().astype(np.float32)
        pipe.nuq_train_targets_ = payload["nuq_y"].numpy()
        state = None
        if "nuq_state" in payload:
            state = _check_nuq_state(payload["nuq_state"], lambda key, what: ValueError(
                f"{path}: malformed stereo-pipeline file: {key!r} {what}"))
        pipe.nuq_ = _restore_nuq(nuq, pipe.nuq_train_embeddings_, pipe.nuq_train_targets_, state, path)
    pipe.history_ = json.loads(payload["history"])
    if "calibration" in payload:
        pipe.calibration_ = dict(json.loads(payload["calibration"]),
                                 scores=payload["calibration_scores"].numpy().astype(np.float32))
    if "other_calibrations" in payload:
        pipe.other_calibrations_ = [dict(c, scores=t.numpy().astype(np.float32)) for c, t in
                                    zip(json.loads(payload["other_calibrations"]), payload["other_calibration_scores"])]
    pipe.training_data_ = json.loads(payload["training_data"])
    pipe.saved_with_version_ = payload.get("_library_version", __version__)
    return pipe


def pretrained_path(name: str) -> Path:
    """The file of the shipped model ``name`` (FileNotFoundError naming the available ones)."""
    path = PRETRAINED_DIR / f"{name}.bayesrisk"
    if not path.is_file():
        available = sorted(p.stem for p in PRETRAINED_DIR.glob("*.bayesrisk")) if PRETRAINED_DIR.is_dir() else []
        raise FileNotFoundError(f"no pretrained model {name!r} in {PRETRAINED_DIR} (available: {available or 'none'})")
    return path


def pipeline_from_checkpoint(cls, path, **params):
    """A ``cls`` pipeline around the network of a training checkpoint (no NUQ, no calibration).

    ``params`` are pipeline parameters; ``max_disp`` and ``head`` default to the checkpoint's
    (its network configuration is used as stored).
    """
    from .training import CHECKPOINT_KIND

    state = load_checked(path, kind=CHECKPOINT_KIND)
    extra = state.get("extra") or {}
    if "model_config" not in extra:
        raise ValueError(f"{path}: the checkpoint does not record its model configuration")
    config = GwcNetConfig.from_dict(extra["model_config"])
    pipe = cls(**{"max_disp": config.max_disp, "head": config.head, **params})
    model = GwcNet(config)
    model.load_state_dict(state["model"])
    pipe.model_ = model.eval()
    pipe.model_config_ = config
    pipe.bin_edges_ = np.asarray(config.bin_edges(), dtype=np.float64)
    pipe.history_ = list(state["history"])
    for name in _EMPTY_STAGES:
        setattr(pipe, name, None)
    pipe.training_data_ = None
    return pipe
