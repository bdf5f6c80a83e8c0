"""Experiment profiles (sizes and settings) and the datasets they use.

``laptop``: the demo's CPU recipe (GwcNet "small", max_disp 64, 120 synthetic scenes with
natural textures + the bundled Middlebury scenes Cloth3/Reindeer/Wood2 at half size, repeated,
for training; cones/teddy/tsukuba/venus for evaluation; NUQ bandwidth chosen by GridSearchCV
with the AUSE(model) scorer), 12 epochs instead of the demo's 14. ``paper``: GwcNet-gc ("paper" preset), max_disp 64
(K = 64 one-pixel bins), a real dataset (``dataset``/``root``), CUDA. ``demo``: what
``bayesrisk demo`` trains and reports (:mod:`bayesrisk.experiments.demo`; its scenes and
settings are the ``DEMO_*`` constants below). ``calibration_holdout`` (any profile) keeps a share
of the real training scenes' blocks out of training and adds them to the calibration set. ``quick``: the same code on tiny settings (32x64
synthetic scenes, max_disp 16, 1 epoch) to check that every table is produced; the demo has
its own quick settings (``DEMO_QUICK``).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace

__all__ = ["Profile", "get_profile", "build_stereo_data", "build_calibration_data", "pipeline_params",
           "nuq_estimator", "PROFILES"]

#: Bundled Middlebury scenes the tables train on (their left images also texture the synthetic scenes).
TRAIN_SCENES = ("Cloth3", "Reindeer", "Wood2")
EVAL_SCENES = ("cones", "teddy", "tsukuba", "venus")


@dataclass
class Profile:
    """Settings shared by every stereo table (units: px, seconds)."""

    name: str = "laptop"
    preset: str = "small"
    max_disp: int = 64
    epochs: int = 12
    batch_size: int = 4
    lr: float = 2e-3
    crop_size: tuple | None = (96, 192)
    n_synthetic: int = 120
    synthetic_size: tuple = (128, 224)
    real_repeats: int = 12
    train_scenes: tuple = TRAIN_SCENES
    calibration_scenes: tuple = ()
    eval_scenes: tuple = EVAL_SCENES
    eval_downscale: float | None = None
    n_eval_synthetic: int = 0
    nuq_pixels_per_image: int = 400
    nuq_bandwidths: tuple = (2.0, 4.0, 8.0)
    n_members: int = 4
    finetune_epochs: int = 1
    finetune_lr: float | None = None
    bootstrap_kind: str = "wild"
    mc_dropout: float = 0.2
    mc_samples: int = 8
    sednet_epochs: int = 30
    dataset: str | None = None
    root: str | None = None
    eval_every: int = 5
    device: str = "cpu"
    seed: int = 0
    tsud_quantiles: tuple = (0.5, 0.75, 0.9, 0.95, 0.99, 1.0)
    fractions: tuple = (0.25, 0.5, 1.0)
    bandwidths: tuple = (1.0, 2.0, 4.0, 8.0, 16.0)
    tabular_samples: int = 600
    tabular_epochs: int = 60
    quick: bool = False
    #: StereoSGBM's search range (px) in the tables; None = ``max_disp``
    sgbm_max_disp: int | None = None
    #: the pipeline's ``nuq_target``; other than "disparity" (the network's residuals), NUQ is
    #: fitted on the real training scenes only with the default "knn" bandwidth, as in the
    #: shipped model (docs/algorithms.md, "The excess-risk model part")
    nuq_target: str = "disparity"
    #: share of the ``HOLDOUT_BLOCK_SIZE`` px blocks of each real training scene kept out of
    #: training and NUQ (:class:`~bayesrisk.stereo.datasets.BlockHoldout`); those pixels join the
    #: calibration set. 0: none
    calibration_holdout: float = 0.0

    #: fields added later, left out of :meth:`to_dict` at their defaults (the model cache's hash of a
    #: profile stays that of before)
    _LATER_DEFAULTS = {"sgbm_max_disp": None, "nuq_target": "disparity", "calibration_holdout": 0.0}

    @property
    def holds_out_blocks(self) -> bool:
        """Whether blocks of the real training scenes are kept for calibration: a
        ``calibration_holdout`` share and real scenes in the training set (``real_repeats``)."""
        return self.calibration_holdout > 0 and self.real_repeats > 0

    @property
    def sgbm_range(self) -> int:
        """StereoSGBM's search range (px): ``sgbm_max_disp``, else ``max_disp``."""
        return self.max_disp if self.sgbm_max_disp is None else int(self.sgbm_max_disp)

    def to_dict(self) -> dict:
        out = asdict(self)
        for key, default in self._LATER_DEFAULTS.items():
            if out.get(key) == default:
                del out[key]
        return out


# ----------------------------------------------------------------- the demo (``bayesrisk demo``)
#: Bundled scenes the demo trains on (and textures its synthetic scenes with).
DEMO_TRAIN_SCENES = ("Cloth3", "Reindeer")
#: Held out from training: the demo calibrates its uncertainty on these (real only: synthetic
#: pixels would outnumber them and calibrate the intervals for the wrong domain): Wood2 and the
#: five scenes bundled for calibration (``BUNDLED_CALIBRATION_SCENES``; Wood2 alone, much harder
#: for the demo network than other scenes, would set every interval by its difficulty). Chosen by
#: the coverage on eight held-out shared Middlebury scenes, not on the evaluation scenes
#: (docs/stereo.md, "The built-in demo").
DEMO_CALIBRATION_SCENES = ("Wood2", "Books", "Dolls", "Moebius", "Cloth1", "Flowerpots")
#: The bundled scenes the demo evaluates on (never trained or calibrated on).
DEMO_EVAL_SCENES = EVAL_SCENES
#: The demo's run: the laptop recipe with its own scenes and 14 epochs.
DEMO = Profile(name="demo", preset="small", max_disp=64, epochs=14, batch_size=4, lr=2e-3, crop_size=(96, 192),
               n_synthetic=120, synthetic_size=(128, 224), real_repeats=12, train_scenes=DEMO_TRAIN_SCENES,
               calibration_scenes=DEMO_CALIBRATION_SCENES, eval_scenes=DEMO_EVAL_SCENES, eval_downscale=None,
               nuq_pixels_per_image=4000, nuq_bandwidths=(2.0, 4.0, 8.0), seed=0, nuq_target="scaled_residual")
#: ``bayesrisk demo --quick``: the under-a-minute smoke run.
DEMO_QUICK = dict(n_synthetic=8, synthetic_size=(64, 96), crop_size=(64, 96), real_repeats=1, epochs=2, batch_size=4,
                  nuq_pixels_per_image=100, nuq_bandwidths=(4.0,), eval_scenes=("tsukuba",), eval_downscale=2.0,
                  calibration_scenes=DEMO_CALIBRATION_SCENES[:1], quick=True)
# -----------------------------------------------------------------

#: The named profiles (before ``quick`` and overrides).
PROFILES = {
    "laptop": Profile(),
    "paper": Profile(name="paper", preset="paper", max_disp=64, epochs=20, batch_size=4, lr=1e-3,
                     crop_size=(256, 512), nuq_pixels_per_image=2000, dataset="kitti2015", device="cuda",
                     n_members=4, finetune_epochs=2, sednet_epochs=50, tabular_samples=2000, tabular_epochs=200),
    "demo": DEMO,
}


def _quick(prof: Profile) -> Profile:
    """Tiny settings: every table in seconds (the demo: its own smoke run)."""
    if prof.name == "demo":
        return replace(prof, **DEMO_QUICK)
    return replace(prof, preset="small", max_disp=16, epochs=2, batch_size=3, crop_size=None, n_synthetic=3,
                   synthetic_size=(32, 64), real_repeats=0, eval_scenes=(), n_eval_synthetic=2,
                   nuq_pixels_per_image=100, nuq_bandwidths=(), n_members=2, finetune_epochs=1, mc_samples=2,
                   sednet_epochs=2, dataset=None, device="cpu" if prof.device == "cuda" else prof.device,
                   tsud_quantiles=(0.5, 1.0), fractions=(0.5, 1.0), bandwidths=(1.0,), tabular_samples=120,
                   tabular_epochs=2, quick=True)


def get_profile(name="laptop", quick=False, **overrides) -> Profile:
    """The named profile (:data:`PROFILES`); ``quick`` shrinks it to seconds; overrides replace fields."""
    if name not in PROFILES:
        raise ValueError(f"unknown profile {name!r}; choose from {sorted(PROFILES)}")
    prof = _quick(PROFILES[name]) if quick else PROFILES[name]
    unknown = set(overrides) - set(Profile.__dataclass_fields__)
    if unknown:
        raise ValueError(f"unknown profile field(s) {sorted(unknown)}; fields: {sorted(Profile.__dataclass_fields__)}")
    return replace(prof, **overrides)


def nuq_estimator(prof: Profile):
    """NUQ of the "ours" rows: a 3-fold GridSearchCV over ``nuq_bandwidths`` scored by the
    AUSE of the model uncertainty (as in the demo); one bandwidth: that one; none: Scott's rule.
    Residual targets (``nuq_target``): the default "knn" bandwidth (the AUSE scorer ranks NUQ's
    own tau**2 against its own targets, which says nothing about the network's errors there)."""
    from sklearn.model_selection import GridSearchCV

    from ..nuq import NUQKernelRegressor
    from ..metrics.scorers import make_ause_scorer

    if prof.nuq_target != "disparity":
        return NUQKernelRegressor()
    bandwidths = [float(b) for b in prof.nuq_bandwidths]
    if not bandwidths:
        return None
    if len(bandwidths) == 1:
        return NUQKernelRegressor(bandwidth=bandwidths[0])
    return GridSearchCV(NUQKernelRegressor(), {"bandwidth": bandwidths}, scoring=make_ause_scorer(kind="model"), cv=3)


def pipeline_params(prof: Profile) -> dict:
    """Keyword arguments of :class:`StereoUncertaintyPipeline` common to every row."""
    decay = (max(1, int(prof.epochs * 0.75)),) if prof.epochs > 1 else ()
    return dict(preset=prof.preset, max_disp=prof.max_disp, epochs=prof.epochs, batch_size=prof.batch_size,
                crop_size=prof.crop_size, lr=prof.lr, lr_decay_epochs=decay, nuq=nuq_estimator(prof),
                nuq_pixels_per_image=prof.nuq_pixels_per_image, nuq_target=prof.nuq_target, device=prof.device,
                random_state=prof.seed, verbose=0)


def build_stereo_data(prof: Profile, fraction: float = 1.0):
    """``(train_set, distinct_train_set, eval_set)``.

    ``train_set`` may repeat the real scenes (``real_repeats``); ``distinct_train_set`` holds
    each training image once (NUQ and SEDNet are fitted on it; with residual ``nuq_target``s: its
    real scenes only). ``fraction`` < 1 keeps a
    seeded subset of the distinct training images (and repeats the kept real scenes).
    """
    import numpy as np
    from torch.utils.data import ConcatDataset, Subset

    from ..stereo.datasets import BundledMiddlebury, bundled_left_images, make_dataset
    from ..stereo.synthetic import SyntheticStereo
    from ..stereo.training import CachedDataset

    def subset(ds, seed_offset):
        if fraction >= 1.0:
            return ds
        n = max(1, int(round(fraction * len(ds))))
        keep = np.sort(np.random.default_rng([prof.seed, seed_offset]).permutation(len(ds))[:n])
        return Subset(ds, keep.tolist())

    if prof.dataset is not None:
        full = make_dataset(prof.dataset, prof.root, max_disp=prof.max_disp)
        idx = np.arange(len(full))
        eval_idx = idx[:: int(prof.eval_every)]
        train = subset(Subset(full, np.setdiff1d(idx, eval_idx).tolist()), 1)
        return train, train, Subset(full, eval_idx.tolist())
    h, w = prof.synthetic_size
    textures = bundled_left_images(prof.train_scenes)
    # training scenes: rendered / decoded once (CachedDataset); occluded pixels are not
    # supervised (as in the demo), the evaluation scenes keep every pixel with ground truth
    synthetic = subset(CachedDataset(SyntheticStereo(prof.n_synthetic, height=h, width=w, max_disp=prof.max_disp,
                                                     seed=prof.seed, texture_images=textures,
                                                     with_occluded=False)), 2)
    parts = [synthetic]
    distinct = [synthetic]
    if prof.real_repeats > 0:
        real = _training_scenes(prof, "train") if prof.holds_out_blocks else _half_size(prof, prof.train_scenes)
        real = subset(CachedDataset(real), 3)
        parts += [real] * int(prof.real_repeats)
        distinct.append(real)
    if prof.eval_scenes:
        eval_set = BundledMiddlebury(list(prof.eval_scenes), max_disp=prof.max_disp, downscale=prof.eval_downscale)
    else:
        eval_set = SyntheticStereo(max(1, prof.n_eval_synthetic), height=h, width=w, max_disp=prof.max_disp,
                                   seed=prof.seed + 10_000, texture_images=textures)
    train = parts[0] if len(parts) == 1 else ConcatDataset(parts)
    if prof.nuq_target != "disparity" and len(distinct) > 1:
        distinct = distinct[1:]  # residual targets: the real scenes (synthetic residuals say little)
    nuq = distinct[0] if len(distinct) == 1 else ConcatDataset(distinct)
    return train, nuq, eval_set


#: Side (px) of the blocks that ``calibration_holdout`` keeps out of training.
HOLDOUT_BLOCK_SIZE = 32


def _half_size(prof: Profile, scenes):
    """The bundled ``scenes`` at half size (the size every profile trains and calibrates on)."""
    from ..stereo.datasets import BundledMiddlebury

    return BundledMiddlebury(scenes, max_disp=prof.max_disp, downscale=2.0)


def _training_scenes(prof: Profile, part: str):
    """``part`` ("train" or "holdout") of the real training scenes under ``calibration_holdout``."""
    from ..stereo.datasets import BlockHoldout

    return BlockHoldout(_half_size(prof, prof.train_scenes), part, fraction=prof.calibration_holdout,
                        block_size=HOLDOUT_BLOCK_SIZE, seed=prof.seed)


def build_calibration_data(prof: Profile):
    """The calibration set, never trained on, or None without any: the held-out
    ``calibration_scenes`` and the held-out blocks of the real training scenes
    (``calibration_holdout``), at half size."""
    from torch.utils.data import ConcatDataset

    parts = []
    if prof.calibration_scenes:
        parts.append(_half_size(prof, prof.calibration_scenes))
    if prof.holds_out_blocks:
        parts.append(_training_scenes(prof, "holdout"))
    if not parts:
        return None
    return parts[0] if len(parts) == 1 else ConcatDataset(parts)
