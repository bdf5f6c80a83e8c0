"""The recipe of the shipped stereo model: train on real + synthetic scenes, fit NUQ, calibrate, ship.

``python -m bayesrisk.experiments pretrain --data-root ../shared/data [--work DIR]`` runs both
stages; ``pretrain train`` and ``pretrain finalize`` run one. Training writes a checkpoint after
every epoch into ``--work`` and resumes from it when run again with the same recipe (a changed
recipe is refused), so the hours-long CPU run can be stopped and continued. ``finalize`` loads the
last checkpoint, fits NUQ on embeddings of the distinct training images, calibrates the
uncertainty on held-out training crops, evaluates on the validation split and writes the model
file (``--ship`` also installs it as the package's pretrained model).

Data split (named in docs/pretrained.md; nothing of the validation or test split is trained on):

- ``train``: :data:`TRAIN_SCENES` of ``<data-root>/real`` (Middlebury 2005/2006 HalfSize, one
  ETH3D scene), the bundled Middlebury scenes Cloth3, Reindeer, Wood2, and procedural synthetic
  scenes textured with the left images of those training scenes only.
- ``calibration``: :data:`CALIBRATION_SCENES` (two Middlebury 2006 scenes) and held-out
  synthetic scenes: not trained on; the risk scales and the conformal quantile are fitted here.
- ``val-real``: :data:`VAL_SCENES` (three Middlebury 2005/2006 scenes, one ETH3D scene, the KITTI
  2012 frame): model and inference choices are measured here.
- ``test``: the bundled scenes cones, teddy, tsukuba, venus (the demo's evaluation scenes).
"""
from __future__ import annotations

import dataclasses
import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["PretrainRecipe", "finalize", "calibration_set", "left_right_calibration_set", "calibrate_left_right", "CALIBRATION_STREET", "real_sets", "group_dataset", "tune_sgbm", "EVAL_GROUPS", "TRAIN_SCENES", "CALIBRATION_SCENES", "VAL_SCENES", "TEST_SCENES", "BUNDLED_TRAIN_SCENES",
           "training_set", "train", "main"]

TRAIN_SCENES = (
    "ETH3D/terrace_2s",
    "Middlebury2005/Art_half_v2", "Middlebury2005/Books_half_v2", "Middlebury2005/Dolls_half_v2",
    "Middlebury2005/Moebius_half_v2",
    "Middlebury2006/Baby1_half", "Middlebury2006/Cloth1_half", "Middlebury2006/Flowerpots_half",
    "Middlebury2006/Rocks1_half",
)
#: held out from network training; the uncertainty calibration is fitted on them (never evaluated on)
CALIBRATION_SCENES = ("Middlebury2006/Cloth4_half", "Middlebury2006/Midd1_half")
VAL_SCENES = (
    "Middlebury2005/Laundry_half", "Middlebury2006/Aloe_half", "Middlebury2006/Bowling1_half",
    "ETH3D/playground_1l", "KITTI2012/000070_10",
)
BUNDLED_TRAIN_SCENES = ("Cloth3", "Reindeer", "Wood2")
TEST_SCENES = ("cones", "teddy", "tsukuba", "venus")
#: the collection's note: these integer-quantised ground truths warp best +0.5 px further
GT_OFFSETS = {s: 0.5 for s in ("Middlebury2005/Art_half_v2", "Middlebury2005/Books_half_v2",
                               "Middlebury2005/Dolls_half_v2", "Middlebury2005/Moebius_half_v2")}


@dataclass
class PretrainRecipe:
    """Everything that defines the shipped model's training run (stored in the model file)."""

    name: str = "real-v1"
    max_disp: int = 128
    model_params: dict = field(default_factory=lambda: {"input_norm": "instance", "correlation": "cosine"})
    epochs: int = 20
    batch_size: int = 4
    lr: float = 1e-3
    crop_size: tuple = (96, 256)
    scale_range: tuple = (0.6, 1.1)
    n_synthetic: int = 200
    synthetic_size: tuple = (192, 384)
    ground_prob: float = 0.3
    thin_prob: float = 0.15
    real_repeats: int = 8
    tsud_quantile: float = 0.95
    seed: int = 0
    #: learning-rate decay milestones (epochs, 0-based); None = one halving at 75 % of ``epochs``
    lr_decay_epochs: tuple | None = None
    #: TSUD from epoch ``ceil(tsud_start * epochs)``
    tsud_start: float = 0.5
    #: fine-tuning: the named recipe whose shipped/finalized model gives the starting weights
    #: (``<PRETRAINED_DIR>/<name>.bayesrisk``); None = random init
    init_weights: str | None = None
    #: extra ``StereoAugment`` keyword arguments (e.g. ``{"asymmetric_prob": 0.5}``)
    augment: dict = field(default_factory=dict)
    #: extra street scenes (road, cars, poles, house fronts; ``render_street_scene``), rendered
    #: at ``synthetic_size`` with seed ``seed + 1`` and added to the pool next to the others
    n_street: int = 0

    #: fields added after the first runs, left out of :meth:`to_dict` at their defaults so that
    #: the stored recipe of an earlier run still compares equal
    _LATER_DEFAULTS = {"lr_decay_epochs": None, "tsud_start": 0.5, "init_weights": None, "augment": {},
                       "n_street": 0}

    def to_dict(self) -> dict:
        out = json.loads(json.dumps(dataclasses.asdict(self)))
        for key, default in self._LATER_DEFAULTS.items():
            if out.get(key) == default:
                del out[key]
        return out

    @property
    def decay_epochs(self) -> tuple:
        if self.lr_decay_epochs is None:
            return (max(1, int(self.epochs * 0.75)),)
        return tuple(int(e) for e in self.lr_decay_epochs)


#: The named recipes. ``real-v2`` continues ``real-v1``'s 20 trained epochs (start it from
#: ``pretrain/real-v1/checkpoint.bayesrisk`` with ``--init-checkpoint``) to 44: the same data and
#: augmentation, the same learning rate on the trained epochs (halved at 15), halved again at 33,
#: TSUD from epoch 10 as before (10 / 44 of the run). ``real-v3`` fine-tunes ``real-v1``'s weights
#: for 12 epochs (a new run: new optimizer, TSUD throughout, LR 5e-4 = real-v1's last, halved at 8)
#: on data aimed at the out-of-domain groups: zoom down to 0.35 (more small disparities, ETH3D's
#: 2-20 px), ground planes in half of the synthetic scenes (street scenes), independent colour
#: jitter of the two views in half of the samples. ``real-v4`` fine-tunes ``real-v1`` the same
#: way (5 epochs, LR 5e-4 halved at 4, TSUD throughout) with one change to its data: 100 street
#: scenes (``render_street_scene``) added to the pool.
RECIPES = {
    "real-v1": PretrainRecipe(),
    "real-v2": PretrainRecipe(name="real-v2", epochs=44, lr_decay_epochs=(15, 33), tsud_start=10 / 44),
    "real-v3": PretrainRecipe(name="real-v3", init_weights="real-v1", epochs=12, lr=5e-4, lr_decay_epochs=(8,),
                              tsud_start=0.0, scale_range=(0.35, 1.1), ground_prob=0.5,
                              augment={"asymmetric_prob": 0.5}),
    "real-v4": PretrainRecipe(name="real-v4", init_weights="real-v1", epochs=5, lr=5e-4, lr_decay_epochs=(4,),
                              tsud_start=0.0, n_street=100),
}


def real_sets(data_root, recipe: PretrainRecipe):
    """The real training scenes: (``RealScenes`` of :data:`TRAIN_SCENES` under
    ``data_root/real``, ``BundledMiddlebury`` of :data:`BUNDLED_TRAIN_SCENES`), at the recipe's
    ``max_disp``."""
    from ..stereo.datasets import BundledMiddlebury, RealScenes

    real = RealScenes(Path(data_root) / "real", scenes=TRAIN_SCENES, offsets=GT_OFFSETS, max_disp=recipe.max_disp)
    bundled = BundledMiddlebury(BUNDLED_TRAIN_SCENES, max_disp=recipe.max_disp)
    return real, bundled


def training_set(data_root, recipe: PretrainRecipe):
    """(augmented training set, distinct training images for NUQ, description dict)."""
    from torch.utils.data import ConcatDataset

    from ..stereo.augment import AugmentedCrops, StereoAugment
    from ..stereo.io import read_image
    from ..stereo.synthetic import SyntheticStereo
    from ..stereo.training import CachedDataset

    real, bundled = real_sets(data_root, recipe)
    textures = [read_image(r.left) for r in real.records] + [read_image(r.left) for r in bundled.records]
    synthetic = CachedDataset(SyntheticStereo(
        recipe.n_synthetic, height=recipe.synthetic_size[0], width=recipe.synthetic_size[1],
        max_disp=recipe.max_disp, seed=recipe.seed, texture_images=textures, with_occluded=False,
        ground_prob=recipe.ground_prob, thin_prob=recipe.thin_prob))
    real_cached = CachedDataset(ConcatDataset([real, bundled]))
    if recipe.n_street:
        synthetic = ConcatDataset([synthetic, CachedDataset(SyntheticStereo(
            recipe.n_street, height=recipe.synthetic_size[0], width=recipe.synthetic_size[1],
            max_disp=recipe.max_disp, seed=recipe.seed + 1, texture_images=textures, with_occluded=False,
            street_prob=1.0))])
    pool = ConcatDataset([synthetic] + [real_cached] * recipe.real_repeats)
    augment = StereoAugment(recipe.crop_size, scale_range=recipe.scale_range, max_disp=recipe.max_disp,
                            **recipe.augment)
    described = {
        "real_scenes": list(TRAIN_SCENES), "bundled_scenes": list(BUNDLED_TRAIN_SCENES),
        "synthetic_scenes": recipe.n_synthetic, "street_scenes": recipe.n_street, "gt_offsets": GT_OFFSETS,
        "calibration_scenes": list(CALIBRATION_SCENES),
        "validation_scenes": list(VAL_SCENES), "test_scenes": list(TEST_SCENES),
    }
    return AugmentedCrops(pool, augment, seed=recipe.seed), ConcatDataset([synthetic, real_cached]), described


def make_pipeline(recipe: PretrainRecipe, *, verbose=1, device="cpu"):
    from ..stereo.pipeline import StereoUncertaintyPipeline

    return StereoUncertaintyPipeline(
        preset="small", max_disp=recipe.max_disp, model_params=dict(recipe.model_params),
        epochs=recipe.epochs, batch_size=recipe.batch_size, crop_size=None, lr=recipe.lr,
        lr_decay_epochs=recipe.decay_epochs, tsud_start=recipe.tsud_start, tsud_quantile=recipe.tsud_quantile,
        model_uncertainty=None, random_state=recipe.seed, verbose=verbose, device=device)


def initial_weights(recipe: PretrainRecipe):
    """The network weights a fine-tuning recipe starts from (None: random init).

    Read from the finalized model file ``<PRETRAINED_DIR>/<recipe.init_weights>.bayesrisk``; its
    network configuration must equal the recipe's.
    """
    if recipe.init_weights is None:
        return None
    from ..stereo.pipeline import PRETRAINED_DIR, StereoUncertaintyPipeline

    path = PRETRAINED_DIR / f"{recipe.init_weights}.bayesrisk"
    if not path.exists():
        raise FileNotFoundError(f"recipe {recipe.name!r} starts from {recipe.init_weights!r}, but {path} does not exist")
    base = StereoUncertaintyPipeline.load(path)
    expected = make_pipeline(recipe, verbose=0).check_params().network.to_dict()
    if base.model_config_.to_dict() != expected:
        raise ValueError(f"{path} has another network configuration than recipe {recipe.name!r}: "
                         f"{base.model_config_.to_dict()} != {expected}")
    return base.model_.state_dict()


def train(data_root, work, recipe: PretrainRecipe | None = None, *, verbose=1, device="cpu",
          init_checkpoint=None):
    """Train (or resume) the network; the checkpoint is ``<work>/checkpoint.bayesrisk``.

    ``init_checkpoint``: the training checkpoint of an earlier run to continue (copied into an
    empty ``work`` folder; the resume check then refuses it unless its data, model and trained
    epochs' schedule match ``recipe``).
    """
    recipe = recipe or PretrainRecipe()
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    if init_checkpoint is not None:
        target = work / "checkpoint.bayesrisk"
        if target.exists():
            raise FileExistsError(f"{target} exists: --init-checkpoint only starts an empty --work folder")
        shutil.copyfile(init_checkpoint, target)
    recipe_file = work / "recipe.json"
    if recipe_file.exists():
        stored = json.loads(recipe_file.read_text())
        if stored != recipe.to_dict():
            changed = sorted(k for k in set(stored) | set(recipe.to_dict()) if stored.get(k) != recipe.to_dict().get(k))
            raise ValueError(f"{work} holds a run of another recipe (fields differ: {changed}); "
                             "use another --work folder")
    else:
        recipe_file.write_text(json.dumps(recipe.to_dict(), indent=1))
    train_set, _, described = training_set(data_root, recipe)
    (work / "data.json").write_text(json.dumps(described, indent=1))
    pipe = make_pipeline(recipe, verbose=verbose, device=device)
    t0 = time.perf_counter()
    pipe.fit(train_set, checkpoint_path=work / "checkpoint.bayesrisk", resume=True,
             initial_state_dict=initial_weights(recipe))
    print(f"training finished in {(time.perf_counter() - t0) / 60:.1f} min; checkpoint {work / 'checkpoint.bayesrisk'}")
    return pipe


#: evaluation groups of the shipped-model table: name -> (source, scenes, StereoSGBM search range in
#: px: the smallest multiple of 16 that covers the group's disparities, as one sets it per dataset)
EVAL_GROUPS = {
    "Middlebury 2005/06 (val-real)": ("real", VAL_SCENES[:3], 128),
    "ETH3D (val-real)": ("real", ("ETH3D/playground_1l",), 32),
    "KITTI 2012 (val-real)": ("real", ("KITTI2012/000070_10",), 160),
    "bundled test": ("bundled", TEST_SCENES, 64),
}
TRAIN_SGBM_RANGE = 128  # StereoSGBM range while tuning on the training scenes (Middlebury HalfSize, ETH3D)
SGBM_BLOCK_SIZES = (3, 5, 7, 9, 11)
NUQ_SETTINGS = {"nuq_pixels_per_image": 1500, "nuq_max_pixels": 60_000, "nuq_components": 32, "nuq_query_stride": 2}
#: NUQ's neighbour search in the shipped file: the approximate IVF index (the exact search's
#: AUSE(model) on every val group, in less time: docs/performance.md)
SHIPPED_NUQ_ALGORITHM = "torch-ivf"
#: inference settings chosen on the val-real groups: the disparity read from the PMF
#: (``point_ablation`` in finalize.json: the mean over +-8 bins around the PMF's most probable
#: bin) and how far "auto" may enlarge a pair with small disparities (``auto_scale_ablation``:
#: 1.5 and 2 tie on the validation groups, 1.5 costs about half the time of 2 where it enlarges)
#: and the fast inference path (the reference's maps up to float rounding, 0.73-0.84x its time:
#: docs/performance.md)
INFERENCE_SETTINGS = {"point_estimate": "mode", "mode_radius": 8, "max_auto_scale": 1.5, "inference_path": "fast"}
#: the ``max_auto_scale`` values compared by the ablation
AUTO_SCALE_VARIANTS = (1.0, 1.5, 2.0)
#: the point estimates compared by the ablation (pipeline parameters)
POINT_ESTIMATE_VARIANTS = {"mean": {"point_estimate": "mean"}, "median": {"point_estimate": "median"},
                           "mode (radius 4)": {"point_estimate": "mode", "mode_radius": 4},
                           "mode (radius 8)": {"point_estimate": "mode", "mode_radius": 8}}


#: the model part of the shipped file (chosen on the val-real groups by
#: benchmarks/stereo_model_part.py, docs/pretrained.md): NUQ on the network's residuals in units of
#: its PMF's spread ("scaled_residual") on cells of the real training scenes at the inference scale
MODEL_PART_SETTINGS = {"nuq_target": "scaled_residual", "nuq_pixels_per_image": 4000}
#: the shipped calibration's conformal score |e| / total**g: g chosen on the val-real groups
#: among 0.5 (the standard deviation), 0.55, ..., 0.7 (docs/model_part_tables.md); a larger g
#: widens the intervals where the total is large and narrows them where it is small
SHIPPED_SCORE_EXPONENT = 0.6


def mark_former_model_part(result: dict) -> dict:
    """Say in ``result``'s NUQ-compression ablation that it measured the former model part
    (tau**2 of disparity targets) when :func:`fit_model_part` replaced it afterwards."""
    comp = result.get("compression")
    if comp and "former model part" not in comp.get("note", ""):
        comp["note"] = ((comp["note"] + "; " if comp.get("note") else "") + "measured for the former model part, "
                        "tau**2 of a NUQ on disparity targets, before the model part was refitted (model_part)")
    return result


def fit_model_part(pipe, data_root, recipe: PretrainRecipe, *, factor=1.0) -> dict:
    """Refit ``pipe``'s model-uncertainty stage with :data:`MODEL_PART_SETTINGS` on the real
    training scenes (network unchanged; the calibration is cleared): NUQ with the "knn"
    bandwidth of these cells (times ``factor``). Returns what was done (for ``finalize.json``)."""
    from torch.utils.data import ConcatDataset

    real, bundled = real_sets(data_root, recipe)
    pipe.set_params(**MODEL_PART_SETTINGS, nuq=shipped_nuq())
    t0 = time.perf_counter()
    pipe.fit_uncertainty(ConcatDataset([real, bundled]))  # the cells, their PCA and the "knn" bandwidth
    if factor != 1.0:
        pipe.refit_nuq(shipped_nuq().set_params(bandwidth=[float(h) * factor for h in pipe.nuq_.bandwidth_]))
    return {"settings": dict(MODEL_PART_SETTINGS), "bandwidth_factor": factor, "n_cells": len(pipe.nuq_train_targets_),
            "scenes": list(TRAIN_SCENES) + list(BUNDLED_TRAIN_SCENES), "seconds": time.perf_counter() - t0}


def shipped_nuq(exact=False):
    """The NUQ estimator of the shipped file (``exact``: the same with the exact search)."""
    from ..nuq import NUQKernelRegressor

    return NUQKernelRegressor(algorithm="torch" if exact else SHIPPED_NUQ_ALGORITHM)


def group_dataset(data_root, source, scenes):
    """The scenes of one evaluation group (an :data:`EVAL_GROUPS` entry): ``source="bundled"``
    reads the bundled Middlebury scenes, any other source ``RealScenes`` under ``data_root/real``;
    no disparity limit (evaluation scores every valid pixel)."""
    from ..stereo.datasets import BundledMiddlebury, RealScenes

    if source == "bundled":
        return BundledMiddlebury(list(scenes), max_disp=1e4)
    return RealScenes(Path(data_root) / "real", scenes=list(scenes), max_disp=1e4)


def calibration_set(data_root, recipe: PretrainRecipe):
    """The held-out real calibration scenes (never trained on, never evaluated on).

    Real scenes only: a first version added 24 held-out synthetic scenes, whose 480 000 pixels
    outweighed the 40 000 real ones and made the intervals too wide on real scenes (98.8 % for a
    nominal 95 % on the test scenes).
    """
    from ..stereo.datasets import RealScenes

    return RealScenes(Path(data_root) / "real", scenes=CALIBRATION_SCENES, max_disp=recipe.max_disp)


#: procedural street scenes that join :data:`CALIBRATION_SCENES` in the calibration of the
#: left-right model part (``left_right=True``; issue 26): a scene family the shipped network never
#: trained on (``render_street_scene``: road, sky, house fronts, cars, poles), rendered with a seed
#: of their own, so that the weight of the left-right part is learned on more than two indoor
#: scenes. Disparities up to 63 px, inside the network's 128 px after the auto scale's 1.5x.
#: docs/left_right_tables.md measures the calibration with and without them.
CALIBRATION_STREET = {"n_scenes": 4, "height": 240, "width": 720, "max_disp": 64, "seed": 90210}


def left_right_calibration_set(data_root, recipe: PretrainRecipe):
    """The calibration scenes of the left-right model part: :func:`calibration_set` and the
    :data:`CALIBRATION_STREET` scenes (``names`` lists them all)."""
    from torch.utils.data import ConcatDataset

    from ..stereo.synthetic import SyntheticStereo

    real = calibration_set(data_root, recipe)
    street = SyntheticStereo(street_prob=1.0, with_occluded=False, **CALIBRATION_STREET)
    both = ConcatDataset([real, street])
    both.names = list(real.names) + street.names
    return both


def calibrate_left_right(pipe, data_root, recipe: PretrainRecipe) -> dict:
    """Add to ``pipe``, calibrated for its model parts without ``left_right``, the calibration of
    ``left_right=True`` (its ``left_right_window``) on :func:`left_right_calibration_set`, kept in
    ``other_calibrations_``; ``calibration_`` and ``left_right`` stay as they were. Returns it."""
    main = pipe.calibration_
    pipe.set_params(left_right=True)
    try:
        pipe.calibrate(left_right_calibration_set(data_root, recipe), score_exponent=SHIPPED_SCORE_EXPONENT)
    finally:
        pipe.set_params(left_right=False)
    left_right = pipe.calibration_
    pipe.calibration_, pipe.other_calibrations_ = main, [left_right]
    return left_right


#: StereoSGBM's uncertainty baselines of the tables: the left-right check, and the census PKRN
#: ratio with the settings of the lowest AUSE on the training scenes (benchmarks/sgbm_fair.py select)
SGBM_PKRN_SETTINGS = {"measure": "pkrn", "window": 9}


def _sgbm_rows(dataset, block_size, max_disp, *, fill="devkit", score=None, **score_params):
    """StereoSGBM's evaluation (holes filled as ``fill``; ``score``: its uncertainty, see
    :func:`~bayesrisk.stereo.sgbm.sgbm_predictor`)."""
    from ..stereo.evaluation import evaluate_predictor
    from ..stereo.sgbm import sgbm_predictor

    predict = sgbm_predictor(max_disp, block_size=block_size, fill=fill, score=score, **score_params)
    return evaluate_predictor(predict, dataset, curves=False)


def _sgbm_settings(sgbm_range) -> dict:
    """How the SGBM rows were made (stored in ``finalize.json``, read by the report)."""
    return {"sgbm_range": sgbm_range, "sgbm_fill": "devkit", "sgbm_pkrn": dict(SGBM_PKRN_SETTINGS)}


def tune_sgbm(data_root, recipe: PretrainRecipe) -> tuple[int, dict]:
    """Block size of StereoSGBM with the lowest EPE on the real training scenes (devkit fill)."""
    real, bundled = real_sets(data_root, recipe)
    from torch.utils.data import ConcatDataset

    data = ConcatDataset([real, bundled])
    scores = {b: _sgbm_rows(data, b, TRAIN_SGBM_RANGE).summary()["epe"] for b in SGBM_BLOCK_SIZES}
    return min(scores, key=scores.get), scores


def _summary_row(evaluation, **extra) -> dict:
    """Pixel-weighted summary plus the mean wall time per pair (s)."""
    seconds = [r["seconds"] for r in evaluation.rows]
    return dict(evaluation.summary(), seconds=float(sum(seconds) / len(seconds)), **extra)


def _evaluate_groups(pipe, data_root, sgbm_block=None, *, calibrated=True, sgbm_range=None):
    """Rows (ours; with ``sgbm_block``: SGBM library settings, SGBM tuned with its left-right
    check as uncertainty, SGBM tuned with its PKRN score) per evaluation group, and per-group
    per-image tables. ``sgbm_range``: SGBM's search range (px); None = each group's
    (:data:`EVAL_GROUPS`)."""
    label = (getattr(pipe, "training_info_", None) or {}).get("recipe", {}).get("name", "ours")
    rows, per_group = [], {}
    for group, (source, scenes, group_range) in EVAL_GROUPS.items():
        ds = group_dataset(data_root, source, scenes)
        ours = pipe.evaluate(ds, calibrated=calibrated)
        rows.append(_summary_row(ours, name=f"{group}: ours ({label})", group=group, method="ours"))
        per_group[group] = ours.to_markdown(label="all (pixel-weighted)")
        if sgbm_block is not None:
            rng = group_range if sgbm_range is None else sgbm_range
            rows.append(_summary_row(_sgbm_rows(ds, 5, rng), name=f"{group}: StereoSGBM (library settings)",
                                     group=group, method="sgbm", sgbm_range=rng))
            rows.append(_summary_row(_sgbm_rows(ds, sgbm_block, rng, score="lr"),
                                     name=f"{group}: StereoSGBM (tuned: block {sgbm_block}; left-right check)",
                                     group=group, method="sgbm_tuned", sgbm_range=rng))
            rows.append(_summary_row(_sgbm_rows(ds, sgbm_block, rng, score="pkrn", **SGBM_PKRN_SETTINGS),
                                     name=f"{group}: StereoSGBM (tuned: block {sgbm_block}; census PKRN)",
                                     group=group, method="sgbm_pkrn", sgbm_range=rng))
    return rows, per_group


def _compression_ablation(pipe, data_root):
    """AUSE(model) on the validation groups: exact search on the raw E-dim embeddings against the
    shipped compact NUQ (PCA + float16 + query stride). Leaves ``pipe`` with the shipped NUQ."""
    shipped = {k: NUQ_SETTINGS[k] for k in ("nuq_components", "nuq_query_stride")}
    raw_X = pipe.nuq_train_embeddings_
    out = {}
    pipe.set_params(nuq_components=None, nuq_query_stride=1)
    pipe.refit_nuq(shipped_nuq(exact=True), embeddings=raw_X)
    rows, _ = _evaluate_groups(pipe, data_root)
    out["exact"] = {r["group"]: r["ause_model"] for r in rows}
    pipe.set_params(**shipped)
    pipe.refit_nuq(shipped_nuq(), embeddings=raw_X)  # the same PCA the fit would learn
    rows, _ = _evaluate_groups(pipe, data_root)
    out["shipped"] = {r["group"]: r["ause_model"] for r in rows}
    out["shipped_settings"] = dict(shipped, nuq_algorithm=SHIPPED_NUQ_ALGORITHM)
    out["embedding_dim"] = int(raw_X.shape[1])
    return out


def _point_ablation(pipe, data_root):
    """EPE and D1 per group (uncalibrated) for each of :data:`POINT_ESTIMATE_VARIANTS`; leaves
    ``pipe`` with :data:`INFERENCE_SETTINGS`."""
    out = {}
    for name, settings in POINT_ESTIMATE_VARIANTS.items():
        pipe.set_params(**settings)
        rows, _ = _evaluate_groups(pipe, data_root, calibrated=False)
        out[name] = {r["group"]: {"epe": r["epe"], "d1": r["d1"]} for r in rows}
    pipe.set_params(**INFERENCE_SETTINGS)
    return out


def _auto_scale_ablation(pipe, data_root):
    """EPE, D1 and s per pair per group (uncalibrated, "auto" scale) for each of
    :data:`AUTO_SCALE_VARIANTS`; leaves ``pipe`` with :data:`INFERENCE_SETTINGS`."""
    out = {}
    for limit in AUTO_SCALE_VARIANTS:
        pipe.set_params(inference_scale="auto", max_auto_scale=limit)
        rows, _ = _evaluate_groups(pipe, data_root, calibrated=False)
        out[str(limit)] = {r["group"]: {"epe": r["epe"], "d1": r["d1"], "seconds": r["seconds"]} for r in rows}
    pipe.set_params(**INFERENCE_SETTINGS)
    return out


def _scale_ablation(pipe, data_root):
    """EPE and D1 per group at inference_scale 1 (the input size) against "auto"."""
    out = {}
    for scale in (1.0, "auto"):
        pipe.set_params(inference_scale=scale)
        rows, _ = _evaluate_groups(pipe, data_root)
        out[str(scale)] = {r["group"]: {"epe": r["epe"], "d1": r["d1"], "seconds": r["seconds"]} for r in rows}
    pipe.set_params(inference_scale="auto")
    return out


def _training_info(pipe, work, recipe, described):
    import torch

    from .report import _source_commit

    trained_commit = (work / "commit.txt").read_text().strip() if (work / "commit.txt").exists() else None
    return {"recipe": recipe.to_dict(), "data": described, "epochs_trained": len(pipe.history_),
            "training_commit": trained_commit, "finalize_commit": _source_commit(),
            "training_hours": sum(h["seconds"] for h in pipe.history_) / 3600, "torch": torch.__version__}


def finalize(data_root, work, recipe: PretrainRecipe | None = None, *, ship=False, out_model=None, verbose=1,
             ablation=True, sgbm_range=None):
    """NUQ + calibration on the trained network, the evaluation table, and the model file.

    The ablations (NUQ compression, point estimate, auto scale) measure NUQ on disparity targets
    at the training embeddings; the file's model part is then refitted as shipped
    (:func:`fit_model_part`) before the calibration.

    ``sgbm_range``: StereoSGBM's search range (px) in the table; None = each group's (:data:`EVAL_GROUPS`).

    Writes ``<work>/finalize.json`` (every number of docs/pretrained.md) and the model file
    (``<work>/<name>.bayesrisk``; ``ship``: also into the package). Returns (pipeline, result).
    """
    from ..stereo.calibration import calibration_record
    from ..stereo.evaluation import format_markdown_table
    from ..stereo.pipeline import PRETRAINED_DIR, StereoUncertaintyPipeline

    recipe = recipe or PretrainRecipe()
    work = Path(work)
    params = make_pipeline(recipe, verbose=verbose).get_params()
    params.update(model_uncertainty="nuq", inference_scale="auto", **NUQ_SETTINGS)
    for key in ("max_disp", "head"):
        params.pop(key)
    pipe = StereoUncertaintyPipeline.from_checkpoint(work / "checkpoint.bayesrisk", **params)
    _, nuq_set, described = training_set(data_root, recipe)
    t0 = time.perf_counter()
    pipe.set_params(nuq_components=None)
    pipe.fit_uncertainty(nuq_set)  # raw embeddings; the ablation then fits the shipped projection
    nuq_seconds = time.perf_counter() - t0
    compression = _compression_ablation(pipe, data_root) if ablation else None
    if not ablation:
        pipe.set_params(**{k: NUQ_SETTINGS[k] for k in ("nuq_components", "nuq_query_stride")})
        pipe.refit_nuq(shipped_nuq(), embeddings=pipe.nuq_train_embeddings_)
    points = _point_ablation(pipe, data_root) if ablation else None
    auto_scales = _auto_scale_ablation(pipe, data_root) if ablation else None
    pipe.set_params(**INFERENCE_SETTINGS)
    model_part = fit_model_part(pipe, data_root, recipe)
    pipe.calibrate(calibration_set(data_root, recipe), score_exponent=SHIPPED_SCORE_EXPONENT)
    scales = _scale_ablation(pipe, data_root) if ablation else None
    left_right = calibrate_left_right(pipe, data_root, recipe)
    pipe.training_info_ = _training_info(pipe, work, recipe, described)
    block, sgbm_scores = tune_sgbm(data_root, recipe)
    rows, per_group = _evaluate_groups(pipe, data_root, sgbm_block=block, sgbm_range=sgbm_range)
    cal = pipe.calibration_
    result = {"table": format_markdown_table(rows), "rows": rows, "per_group": per_group,
              "sgbm_block_epe": sgbm_scores, "sgbm_block": block, **_sgbm_settings(sgbm_range),
              "compression": compression, "scale_ablation": scales,
              "point_ablation": points, "auto_scale_ablation": auto_scales,
              "inference_settings": dict(INFERENCE_SETTINGS), "calibration": calibration_record(cal),
              "left_right_calibration": calibration_record(left_right),
              "nuq_seconds": nuq_seconds, "training_info": pipe.training_info_, "model_part": model_part}
    mark_former_model_part(result)
    (work / "finalize.json").write_text(json.dumps(result, indent=1, default=float))
    target = Path(out_model) if out_model else work / f"{recipe.name}.bayesrisk"
    pipe.save(target, overwrite=True)
    if ship:
        PRETRAINED_DIR.mkdir(parents=True, exist_ok=True)
        pipe.save(PRETRAINED_DIR / f"{recipe.name}.bayesrisk", overwrite=True)
    print(result["table"])
    print(f"calibration: a = {cal['data_scale']:.4g}, b = {cal['model_scale']:.4g} on {cal['n_pixels']} pixels; "
          f"model file {target} ({target.stat().st_size / 1e6:.1f} MB)")
    return pipe, result


def reevaluate(data_root, work, recipe: PretrainRecipe | None = None, *, recalibrate=True, ship=False,
               update_settings=False, sgbm_range=None, model_part=False):
    """Recalibrate (optionally) the finalized model of ``work`` and redo the evaluation table,
    keeping the ablations of the previous ``finalize.json``; StereoSGBM's block size is tuned
    again (today's fill) and its rows redone (``sgbm_range`` as in :func:`finalize`). ``update_settings``: first apply
    today's :data:`INFERENCE_SETTINGS` (after measuring the point-estimate and auto-scale
    ablations the record lacks) and refit NUQ with :func:`shipped_nuq` on the stored
    embeddings (implies ``recalibrate``). ``model_part``: refit the model part with
    :func:`fit_model_part` (implies ``recalibrate``). Returns (pipeline, result)."""
    from ..stereo.calibration import calibration_record
    from ..stereo.evaluation import format_markdown_table
    from ..stereo.pipeline import PRETRAINED_DIR, StereoUncertaintyPipeline

    recipe = recipe or PretrainRecipe()
    work = Path(work)
    result = json.loads((work / "finalize.json").read_text())
    pipe = StereoUncertaintyPipeline.load(work / f"{recipe.name}.bayesrisk")
    if update_settings:
        pipe.refit_nuq(shipped_nuq())
        if "point_ablation" not in result:
            result["point_ablation"] = _point_ablation(pipe, data_root)
        if "auto_scale_ablation" not in result:
            result["auto_scale_ablation"] = _auto_scale_ablation(pipe, data_root)
        pipe.set_params(**INFERENCE_SETTINGS)
        result["inference_settings"] = dict(INFERENCE_SETTINGS)
        if result.get("compression"):
            result["compression"]["shipped_settings"]["nuq_algorithm"] = SHIPPED_NUQ_ALGORITHM
            result["compression"]["note"] = ("AUSE columns measured with the exact search; the file now searches "
                                             f"with {SHIPPED_NUQ_ALGORITHM} (docs/performance.md)")
        recalibrate = True
    if model_part:
        result["model_part"] = fit_model_part(pipe, data_root, recipe)
        mark_former_model_part(result)
        recalibrate = True
    if recalibrate:
        pipe.calibrate(calibration_set(data_root, recipe), score_exponent=SHIPPED_SCORE_EXPONENT)
        left_right = calibrate_left_right(pipe, data_root, recipe)
        result["left_right_calibration"] = calibration_record(left_right)
    from .report import _source_commit

    pipe.training_info_ = dict(pipe.training_info_, finalize_commit=_source_commit())
    block, sgbm_scores = tune_sgbm(data_root, recipe)
    rows, per_group = _evaluate_groups(pipe, data_root, sgbm_block=block, sgbm_range=sgbm_range)
    result.update(sgbm_block=block, sgbm_block_epe=sgbm_scores, **_sgbm_settings(sgbm_range))
    cal = pipe.calibration_
    result.update(table=format_markdown_table(rows), rows=rows, per_group=per_group,
                  calibration=calibration_record(cal), training_info=pipe.training_info_)
    (work / "finalize.json").write_text(json.dumps(result, indent=1, default=float))
    pipe.save(work / f"{recipe.name}.bayesrisk", overwrite=True)
    if ship:
        pipe.save(PRETRAINED_DIR / f"{recipe.name}.bayesrisk", overwrite=True)
    print(result["table"])
    return pipe, result


def main(argv=None) -> int:
    import argparse

    import torch

    parser = argparse.ArgumentParser(prog="python -m bayesrisk.experiments pretrain", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("stage", nargs="?", default="all", choices=("all", "train", "finalize", "reevaluate", "docs"),
                        help="all = train + finalize; reevaluate = recalibrate the finalized model and redo its table; "
                             "docs = rewrite docs/pretrained.md's generated blocks from pretrain/*/finalize.json")
    parser.add_argument("--data-root", help="folder holding real/ (the real stereo scenes; all stages but docs)")
    parser.add_argument("--work", default="pretrain-work", help="checkpoint and log folder (resumable)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--recipe", default="real-v1", choices=sorted(RECIPES), help="the named recipe to run")
    parser.add_argument("--init-checkpoint", default=None,
                        help="train: continue this earlier run's checkpoint (e.g. pretrain/real-v1/checkpoint.bayesrisk)")
    parser.add_argument("--ship", action="store_true",
                        help="finalize: also install the model as the package's pretrained model")
    parser.add_argument("--update-settings", action="store_true",
                        help="reevaluate: apply today's point estimate and NUQ search to the finalized model first")
    parser.add_argument("--model-part", action="store_true",
                        help="reevaluate: refit the model part with MODEL_PART_SETTINGS first (docs/pretrained.md)")
    parser.add_argument("--sgbm-range", type=int, default=None,
                        help="finalize/reevaluate: StereoSGBM's search range (px); default: each group's (EVAL_GROUPS)")
    parser.add_argument("--no-ablation", action="store_true",
                        help="finalize: skip the NUQ-compression and inference-scale ablations (faster)")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.stage == "docs":
        from .pretrain_docs import write_pretrained_docs

        print(f"wrote {write_pretrained_docs()}")
        return 0
    if args.data_root is None:
        parser.error(f"stage {args.stage!r} needs --data-root")
    recipe = RECIPES[args.recipe]
    if args.stage in ("all", "train"):
        train(args.data_root, args.work, recipe, device=args.device, init_checkpoint=args.init_checkpoint)
    if args.stage in ("all", "finalize"):
        finalize(args.data_root, args.work, recipe, ship=args.ship, ablation=not args.no_ablation,
                 sgbm_range=args.sgbm_range)
    if args.stage == "reevaluate":
        reevaluate(args.data_root, args.work, recipe, ship=args.ship, update_settings=args.update_settings,
                   sgbm_range=args.sgbm_range, model_part=args.model_part)
    return 0
