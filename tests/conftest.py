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


def small_fitted_nuq(algorithm="auto", n=2000, d=6):
    """A NUQ fitted on a seeded 1-D-signal problem and 700 queries, chunked by 100 (engine tests)."""
    from bayesrisk.nuq import NUQKernelRegressor

    rng = np.random.default_rng(0)
    X = rng.normal(size=(n, d))
    y = np.sin(X[:, 0]) + 0.1 * rng.normal(size=n)
    Q = rng.normal(size=(700, d))
    nuq = NUQKernelRegressor(bandwidth=0.35, n_neighbors=30, batch_size=100, algorithm=algorithm).fit(X, y)
    return nuq, Q


def load_script(path, name):
    """Import the script at ``path`` (a benchmark or docs generator, not a package module)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
