"""Shared fixtures: tiny stereo data and a tiny fitted pipeline (module-scoped, seconds)."""
import numpy as np
import pytest


@pytest.fixture(scope="session")
def tiny_stereo():
    from bayesrisk.stereo.synthetic import SyntheticStereo

    return SyntheticStereo(4, height=32, width=64, max_disp=16, seed=0, with_occluded=False)


@pytest.fixture(scope="session")
def tiny_pipeline(tiny_stereo):
    from bayesrisk.stereo.pipeline import StereoUncertaintyPipeline

    pipe = StereoUncertaintyPipeline(max_disp=16, epochs=2, batch_size=2, crop_size=None,
                                     nuq_pixels_per_image=40, random_state=0, verbose=0)
    return pipe.fit(tiny_stereo)


@pytest.fixture
def rng():
    return np.random.default_rng(0)
