"""Checked files (bayesrisk.persistence), the pipeline's save/load, pickling and determinism.

Damaged, foreign, newer and non-bayesrisk files must fail with a message that names the file
and the problem; saving never replaces a file silently; an interrupted write leaves the old
file intact; loading never unpickles code (``torch.load(weights_only=True)`` everywhere).
"""
import hashlib
import io
import os
import pickle
import re
import stat
from pathlib import Path

import joblib
import numpy as np
import pytest
import torch

import bayesrisk
from bayesrisk import _files, persistence
from bayesrisk.persistence import (
    FORMAT_VERSION,
    atomic_write_bytes,
    load_checked,
    save_checked,
)
from bayesrisk.stereo import io as stereo_io

PACKAGE = Path(bayesrisk.__file__).parent


# --------------------------------------------------------------------------- checked files
def _payload():
    return {"w": torch.arange(6, dtype=torch.float32).reshape(2, 3), "name": "x", "n": 3, "l": [1, 2.5]}


def test_round_trip(tmp_path):
    p = save_checked(_payload(), tmp_path / "f.bayesrisk", kind="test")
    out = load_checked(p, kind="test")
    assert torch.equal(out["w"], _payload()["w"]) and out["name"] == "x" and out["l"] == [1, 2.5]
    assert out["_library_version"] == bayesrisk.__version__


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nope\.bayesrisk"):
        load_checked(tmp_path / "nope.bayesrisk", kind="test")


@pytest.mark.parametrize("where", [0.02, 0.5, 0.98])
def test_flipped_bytes_fail_clearly(tmp_path, where):
    p = save_checked(_payload(), tmp_path / "f.bayesrisk", kind="test")
    data = bytearray(p.read_bytes())
    i = int(where * len(data))
    data[i : i + 4] = bytes(b ^ 0xFF for b in data[i : i + 4])
    p.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"f\.bayesrisk.*(damaged|not a readable|not a bayesrisk|checksum)"):
        load_checked(p, kind="test")


def test_flipped_payload_byte_fails_checksum(tmp_path):
    """A flip inside the stored payload (zip entries are stored uncompressed) hits the checksum."""
    big = {"w": torch.zeros(4096, dtype=torch.float32)}
    p = save_checked(big, tmp_path / "f.bayesrisk", kind="test")
    data = bytearray(p.read_bytes())
    # the payload's own float zeros: a long run of zero bytes in the middle of the file
    i = data.find(b"\x00" * 4096) + 2048
    data[i] ^= 0x01
    p.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"f\.bayesrisk.*(checksum|damaged|not a readable)"):
        load_checked(p, kind="test")


@pytest.mark.parametrize("keep", [0, 10, 0.5, -1])
def test_truncated_file_fails_clearly(tmp_path, keep):
    p = save_checked(_payload(), tmp_path / "f.bayesrisk", kind="test")
    data = p.read_bytes()
    n = int(keep * len(data)) if isinstance(keep, float) else (len(data) + keep if keep < 0 else keep)
    p.write_bytes(data[:n])
    with pytest.raises(ValueError, match=r"f\.bayesrisk.*(damaged|not a readable)"):
        load_checked(p, kind="test")


def test_other_kind_fails(tmp_path):
    p = save_checked(_payload(), tmp_path / "f.bayesrisk", kind="stereo-checkpoint")
    with pytest.raises(ValueError, match=r"holds a 'stereo-checkpoint', expected a 'stereo-pipeline'"):
        load_checked(p, kind="stereo-pipeline")


def _envelope(payload, **changes):
    buf = io.BytesIO()
    torch.save(payload, buf)
    data = buf.getvalue()
    env = {"format": "bayesrisk", "kind": "test", "format_version": FORMAT_VERSION,
           "library_version": "99.0", "sha256": hashlib.sha256(data).hexdigest(),
           "payload": torch.frombuffer(bytearray(data), dtype=torch.uint8)}
    env.update(changes)
    return env


@pytest.mark.parametrize("version", [FORMAT_VERSION + 1, 0, "1"])
def test_unsupported_format_version(tmp_path, version):
    p = tmp_path / "new.bayesrisk"
    torch.save(_envelope(_payload(), format_version=version), p)
    with pytest.raises(ValueError, match=r"new\.bayesrisk has format version .*Upgrade bayesrisk"):
        load_checked(p, kind="test")


def test_wrong_checksum_field(tmp_path):
    p = tmp_path / "f.bayesrisk"
    torch.save(_envelope(_payload(), sha256="0" * 64), p)
    with pytest.raises(ValueError, match=r"f\.bayesrisk is damaged: its checksum"):
        load_checked(p, kind="test")


def test_plain_torch_file_is_not_a_bayesrisk_file(tmp_path):
    p = tmp_path / "weights.pt"
    torch.save({"state_dict": {"w": torch.zeros(3)}}, p)
    with pytest.raises(ValueError, match=r"weights\.pt is not a bayesrisk file"):
        load_checked(p, kind="test")
    torch.save(torch.zeros(3), p)
    with pytest.raises(ValueError, match=r"weights\.pt is not a bayesrisk file"):
        load_checked(p, kind="test")


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned > /dev/null",))


def test_pickled_code_is_never_run(tmp_path):
    """A torch file carrying an arbitrary object is refused by weights_only=True, never executed."""
    p = tmp_path / "evil.bayesrisk"
    torch.save({"format": "bayesrisk", "payload": _Evil()}, p)
    with pytest.raises(ValueError, match=r"evil\.bayesrisk is not a readable bayesrisk file"):
        load_checked(p, kind="test")
    # an intact envelope whose inner payload holds code is refused too
    env = _envelope({"x": _Evil()})
    torch.save(env, p)
    with pytest.raises(Exception, match=r"(?i)weights_only|unsupported|global"):
        load_checked(p, kind="test")


def test_inner_payload_error_names_file(tmp_path):
    p = tmp_path / "inner.bayesrisk"
    torch.save(_envelope({"x": _Evil()}), p)
    with pytest.raises(ValueError, match=r"inner\.bayesrisk"):
        load_checked(p, kind="test")


def test_not_a_torch_file(tmp_path):
    p = tmp_path / "junk.bayesrisk"
    p.write_bytes(b"hello world" * 100)
    with pytest.raises(ValueError, match=r"junk\.bayesrisk is not a readable bayesrisk file"):
        load_checked(p, kind="test")
    p.write_bytes(b"")
    with pytest.raises(ValueError, match=r"junk\.bayesrisk"):
        load_checked(p, kind="test")


def test_torch_load_always_weights_only():
    """Every torch.load in the package source passes weights_only=True (grep over the source)."""
    offenders = []
    for path in PACKAGE.rglob("*.py"):
        text = path.read_text()
        for m in re.finditer(r"torch\.load\(", text):
            # the call's argument text up to the matching parenthesis
            depth, j = 1, m.end()
            while depth and j < len(text):
                depth += {"(": 1, ")": -1}.get(text[j], 0)
                j += 1
            call = text[m.start() : j]
            if not re.search(r"weights_only\s*=\s*True", call):
                line = text.count("\n", 0, m.start()) + 1
                offenders.append(f"{path.relative_to(PACKAGE)}:{line}: {call}")
        if re.search(r"\bpickle\.loads?\(|\bjoblib\.load\(|\bdill\.", text):
            offenders.append(f"{path.relative_to(PACKAGE)}: uses pickle/joblib loading")
    assert not offenders, "\n".join(offenders)


def test_no_overwrite_without_flag(tmp_path):
    p = save_checked(_payload(), tmp_path / "f.bayesrisk", kind="test")
    before = p.read_bytes()
    with pytest.raises(FileExistsError, match=r"f\.bayesrisk already exists"):
        save_checked({"other": 1}, p, kind="test")
    assert p.read_bytes() == before
    save_checked({"other": 1}, p, kind="test", overwrite=True)
    assert load_checked(p, kind="test")["other"] == 1
    with pytest.raises(IsADirectoryError, match="directory"):
        atomic_write_bytes(b"x", tmp_path, overwrite=True)


def test_interrupted_write_keeps_old_file(tmp_path, monkeypatch):
    p = save_checked(_payload(), tmp_path / "f.bayesrisk", kind="test")
    before = p.read_bytes()

    def boom(*args, **kwargs):
        raise KeyboardInterrupt("killed during fsync")

    monkeypatch.setattr(_files.os, "fsync", boom)
    with pytest.raises(KeyboardInterrupt):
        save_checked({"new": torch.ones(100)}, p, kind="test", overwrite=True)
    monkeypatch.undo()
    assert p.read_bytes() == before
    assert sorted(x.name for x in tmp_path.iterdir()) == ["f.bayesrisk"]  # no temporary left behind
    assert torch.equal(load_checked(p, kind="test")["w"], _payload()["w"])


def test_interrupted_rename_keeps_old_file(tmp_path, monkeypatch):
    p = save_checked(_payload(), tmp_path / "f.bayesrisk", kind="test")
    before = p.read_bytes()
    monkeypatch.setattr(_files.os, "replace", lambda *a: (_ for _ in ()).throw(OSError("disk full")))
    with pytest.raises(OSError, match="disk full"):
        save_checked({"new": 1}, p, kind="test", overwrite=True)
    monkeypatch.undo()
    assert p.read_bytes() == before and len(list(tmp_path.iterdir())) == 1


def test_unsaveable_payload_leaves_no_file(tmp_path):
    with pytest.raises(Exception):
        save_checked({"f": lambda x: x}, tmp_path / "f.bayesrisk", kind="test")
    assert not list(tmp_path.iterdir())


# --------------------------------------------------------------------------- pipeline files
@pytest.fixture(scope="module")
def tiny_pipeline():
    from bayesrisk.stereo import StereoUncertaintyPipeline, SyntheticStereo

    torch.set_num_threads(1)
    ds = SyntheticStereo(2, height=32, width=64, max_disp=16, seed=0)
    pipe = StereoUncertaintyPipeline(max_disp=16, epochs=1, crop_size=None, nuq_pixels_per_image=20,
                                     verbose=0, random_state=0).fit(ds)
    return pipe, ds


def test_pipeline_save_load_identical(tiny_pipeline, tmp_path):
    from bayesrisk.stereo import StereoUncertaintyPipeline

    pipe, ds = tiny_pipeline
    p = pipe.save(tmp_path / "m.bayesrisk")
    with pytest.raises(FileExistsError, match=r"m\.bayesrisk"):
        pipe.save(p)
    loaded = StereoUncertaintyPipeline.load(p)
    s = ds[1]
    a, b = pipe.predict(s["left"], s["right"]), loaded.predict(s["left"], s["right"])
    for name, arr in a.maps().items():
        if name in ("disparity", "data_uncertainty", "lower", "upper"):  # network outputs: bitwise
            np.testing.assert_array_equal(arr, b.maps()[name], err_msg=name)
        else:  # NUQ is refitted on load from the stored embeddings: equal up to float64 rounding
            np.testing.assert_allclose(arr, b.maps()[name], rtol=1e-9, atol=0, err_msg=name)
    sd1, sd2 = pipe.model_.state_dict(), loaded.model_.state_dict()
    assert sd1.keys() == sd2.keys() and all(torch.equal(sd1[k], sd2[k]) for k in sd1)


def test_pipeline_load_rejects_checkpoint_and_damage(tiny_pipeline, tmp_path):
    from bayesrisk.stereo import StereoUncertaintyPipeline

    pipe, _ = tiny_pipeline
    ck = save_checked({"model": {}}, tmp_path / "checkpoint.bayesrisk", kind="stereo-checkpoint")
    with pytest.raises(ValueError, match=r"checkpoint\.bayesrisk holds a 'stereo-checkpoint', expected a 'stereo-pipeline'"):
        StereoUncertaintyPipeline.load(ck)
    p = pipe.save(tmp_path / "m.bayesrisk")
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    with pytest.raises(ValueError, match=r"m\.bayesrisk.*(damaged|not a readable)"):
        StereoUncertaintyPipeline.load(p)
    with pytest.raises(FileNotFoundError, match="missing"):
        StereoUncertaintyPipeline.load(tmp_path / "missing.bayesrisk")


def test_cli_predict_reports_bad_model_file(tmp_path):
    from bayesrisk.stereo.cli import main

    bad = tmp_path / "m.bayesrisk"
    bad.write_bytes(b"garbage")
    img = tmp_path / "a.png"
    img.write_bytes(b"")
    assert main(["predict", str(bad), str(img), str(img), "--out", str(tmp_path / "o")]) == 2


def test_pipeline_pickle_round_trip(tiny_pipeline):
    pipe, ds = tiny_pipeline
    s = ds[0]
    ref = pipe.predict(s["left"], s["right"])
    for dumps, loads in ((pickle.dumps, pickle.loads),):
        clone = loads(dumps(pipe))
        out = clone.predict(s["left"], s["right"])
        np.testing.assert_array_equal(ref.disparity, out.disparity)
        np.testing.assert_array_equal(ref.model_uncertainty, out.model_uncertainty)


def test_pipeline_deterministic_across_fits():
    from bayesrisk.stereo import StereoUncertaintyPipeline, SyntheticStereo

    torch.set_num_threads(1)
    ds = SyntheticStereo(2, height=32, width=64, max_disp=16, seed=1)
    preds = []
    for _ in range(2):
        pipe = StereoUncertaintyPipeline(max_disp=16, epochs=1, crop_size=(32, 48), nuq_pixels_per_image=20,
                                         verbose=0, random_state=3).fit(ds)
        s = ds[0]
        preds.append(pipe.predict(s["left"], s["right"]))
    for name in preds[0].maps():
        np.testing.assert_array_equal(preds[0].maps()[name], preds[1].maps()[name], err_msg=name)


# --------------------------------------------------------------------------- estimators
def _data(n=60, d=3, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d))
    return X, X[:, 0] + 0.1 * rng.normal(size=n)


def _estimators():
    from bayesrisk.meta import BayesRiskRegressor
    from bayesrisk.nuq import NUQKernelRegressor
    from bayesrisk.ordinal import OrdinalDistributionRegressor

    return {
        "odr": lambda: OrdinalDistributionRegressor(n_bins=8, max_epochs=3, random_state=0),
        "nuq": lambda: NUQKernelRegressor(n_neighbors=10, bandwidth=0.5),
        "brr": lambda: BayesRiskRegressor(
            estimator=OrdinalDistributionRegressor(n_bins=8, max_epochs=3, random_state=0),
            nuq=NUQKernelRegressor(n_neighbors=10, bandwidth=0.5)),
    }


def _outputs(est, X):
    u = est.predict_uncertainty(X)
    return [np.asarray(est.predict(X))] + [np.asarray(v) for v in (u.data, u.model) if v is not None]


@pytest.mark.filterwarnings("ignore::UserWarning")
@pytest.mark.parametrize("name", ["odr", "nuq", "brr"])
def test_estimator_pickle_joblib_round_trip(name, tmp_path):
    X, y = _data()
    est = _estimators()[name]().fit(X, y)
    ref = _outputs(est, X)
    p = tmp_path / "e.joblib"
    joblib.dump(est, p)
    for clone in (pickle.loads(pickle.dumps(est)), joblib.load(p)):
        for a, b in zip(ref, _outputs(clone, X)):
            np.testing.assert_array_equal(a, b)


@pytest.mark.filterwarnings("ignore::UserWarning")
@pytest.mark.parametrize("name", ["odr", "nuq", "brr"])
def test_estimator_same_random_state_bitwise(name):
    X, y = _data(seed=2)
    a = _outputs(_estimators()[name]().fit(X, y), X)
    b = _outputs(_estimators()[name]().fit(X, y), X)
    for u, v in zip(a, b):
        np.testing.assert_array_equal(u, v)


@pytest.mark.parametrize("value", [np.zeros(3), np.float64(1.5), np.int64(2)])
def test_save_refuses_what_load_refuses(tmp_path, value):
    """(docs/reliability.md S10) a payload load_checked would refuse is refused at save, by its place."""
    path = tmp_path / "x.bayesrisk"
    with pytest.raises(TypeError, match=r"payload\['a'\]\['b'\] is a numpy\."):
        save_checked({"a": {"b": value}, "ok": torch.zeros(2)}, path, kind="t")
    assert not path.exists()
    save_checked({"a": {"b": [1, 2.0, "s", None, torch.ones(1)]}}, path, kind="t")
    assert load_checked(path, kind="t")["a"]["b"][:4] == [1, 2.0, "s", None]


# --------------------------------------------------------------------------- atomic writes: symlinks, special files, modes, stale temporaries
def test_overwrite_through_a_symlink_keeps_the_link(tmp_path):
    target = save_checked({"v": 1}, tmp_path / "real.bayesrisk", kind="t")
    link = tmp_path / "link.bayesrisk"
    link.symlink_to(target.name)
    save_checked({"v": 2}, link, kind="t", overwrite=True)
    assert link.is_symlink() and os.readlink(link) == "real.bayesrisk"
    assert load_checked(target, kind="t")["v"] == 2
    with pytest.raises(FileExistsError, match=r"link\.bayesrisk already exists"):
        save_checked({"v": 3}, link, kind="t")
    # the same for the stereo writers
    stereo_io.write_pfm(tmp_path / "a.pfm", np.zeros((2, 2)))
    (tmp_path / "b.pfm").symlink_to("a.pfm")
    stereo_io.write_pfm(tmp_path / "b.pfm", np.ones((2, 2)), overwrite=True)
    assert (tmp_path / "b.pfm").is_symlink() and stereo_io.read_pfm(tmp_path / "a.pfm").sum() == 4


def test_special_files_are_never_replaced(tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(ValueError, match=r"fifo exists and is not a regular file"):
        save_checked({"v": 1}, fifo, kind="t", overwrite=True)
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
    (tmp_path / "dev").symlink_to("/dev/null")  # a link to a device: refused too
    with pytest.raises(ValueError, match=r"dev exists and is not a regular file"):
        stereo_io.write_pfm(tmp_path / "dev", np.zeros((2, 2)), overwrite=True)
    assert os.path.islink(tmp_path / "dev")


def test_new_files_get_umask_mode_and_replaced_files_keep_theirs(tmp_path):
    old = os.umask(0o022)
    try:
        p = save_checked({"v": 1}, tmp_path / "m.bayesrisk", kind="t")
        q = stereo_io.write_pfm(tmp_path / "m.pfm", np.zeros((2, 2)))
        r = stereo_io.write_kitti_disparity(tmp_path / "m.png", np.ones((2, 2)))
        for f in (p, q, r):
            assert stat.S_IMODE(os.stat(f).st_mode) == 0o644, f
        os.chmod(p, 0o600)
        save_checked({"v": 2}, p, kind="t", overwrite=True)
        assert stat.S_IMODE(os.stat(p).st_mode) == 0o600
    finally:
        os.umask(old)


def test_stale_temporaries_of_dead_processes_are_removed(tmp_path):
    dead = tmp_path / ".m.bayesrisk.tmp-999999999"  # above Linux's pid_max: no such process
    dead.write_bytes(b"half")
    alive = tmp_path / f".m.bayesrisk.tmp-{os.getppid()}"
    alive.write_bytes(b"another writer")
    save_checked({"v": 1}, tmp_path / "m.bayesrisk", kind="t")
    assert not dead.exists() and alive.exists()


# --------------------------------------------------------------------------- messages for files that are not bayesrisk files
class _Code:
    def __reduce__(self):
        return (os.system, ("true",))


def test_pickled_file_refusal_never_advises_turning_protection_off(tmp_path):
    p = tmp_path / "evil.bayesrisk"
    torch.save({"x": _Code()}, p)
    with pytest.raises(ValueError) as err:
        load_checked(p, kind="t")
    text = str(err.value)
    assert "evil.bayesrisk" in text and "could run code" in text
    assert "weights_only" not in text and "False" not in text
    env = {"format": "bayesrisk", "kind": "t", "format_version": 1, "library_version": "x"}
    inner = __import__("io").BytesIO()
    torch.save({"x": _Code()}, inner)
    data = inner.getvalue()
    env.update(sha256=__import__("hashlib").sha256(data).hexdigest(),
               payload=torch.frombuffer(bytearray(data), dtype=torch.uint8))
    torch.save(env, p)
    with pytest.raises(ValueError) as err:
        load_checked(p, kind="t")
    assert "could run code" in str(err.value) and "weights_only" not in str(err.value)


def test_non_model_files_get_a_plain_message(tmp_path):
    p = tmp_path / "report.md"
    p.write_text("# report\n\nEPE 1.2 px\n")
    with pytest.raises(ValueError) as err:
        load_checked(p, kind="t")
    assert "report.md is not a readable bayesrisk file: not a torch archive" in str(err.value)
    assert "weights_only" not in str(err.value) and "torch.load" not in str(err.value)


def test_model_path_that_is_a_directory(tmp_path):
    save_checked({"v": 1}, tmp_path / "model.bayesrisk", kind="t")
    with pytest.raises(IsADirectoryError, match=r"is a directory, expected a bayesrisk file; did you mean .*model\.bayesrisk"):
        load_checked(tmp_path, kind="t")
    assert persistence.atomic_write_bytes  # still exported from persistence
