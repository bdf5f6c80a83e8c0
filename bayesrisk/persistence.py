"""Versioned, checksummed, atomically written files for models and checkpoints.

A bayesrisk file is a small torch "envelope" dict::

    {"format": "bayesrisk", "kind": <str>, "format_version": <int>,
     "library_version": <str>, "sha256": <hex of payload bytes>, "payload": uint8 tensor}

where ``payload`` is itself a ``torch.save`` of plain tensors, numbers, strings, lists and
dicts. Both levels are read with ``torch.load(weights_only=True)``: loading never runs
pickled code. Writes go to a temporary file in the same folder, are flushed to disk, then
renamed over the target, so an interrupted write never leaves a half-written file behind.
"""
from __future__ import annotations

import hashlib
import io
import pickle
from pathlib import Path

import torch

from . import __version__
from ._files import atomic_write_bytes

__all__ = ["FORMAT_VERSION", "save_checked", "load_checked", "atomic_write_bytes"]

FORMAT_NAME = "bayesrisk"
#: Bumped whenever the payload layout changes incompatibly.
FORMAT_VERSION = 1


def save_checked(payload: dict, path, *, kind: str, overwrite: bool = False) -> Path:
    """Save ``payload`` (tensors and plain Python values only) as a checked bayesrisk file.

    Parameters
    ----------
    payload : dict
        Content; must be loadable with ``torch.load(weights_only=True)``.
    path : str or Path
        Target file.
    kind : str
        What the file holds (e.g. ``"stereo-pipeline"``, ``"stereo-checkpoint"``); checked
        on load so that one kind of file is never mistaken for another.
    overwrite : bool
        Replace an existing file. Default False: an existing file raises FileExistsError.

    Raises
    ------
    TypeError
        Before anything is written, when the payload holds a value that :func:`load_checked`
        would refuse (numpy arrays and scalars, other Python objects), naming where it is.
    """
    buf = io.BytesIO()
    torch.save(payload, buf)
    data = buf.getvalue()
    try:  # what load_checked will do: a payload it refuses is never written
        torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:
        where, value = _first_unsafe(payload, "payload")
        what = f"{where} is a {type(value).__module__}.{type(value).__name__}" if where else str(exc).splitlines()[0]
        raise TypeError(
            f"cannot save: {what}, which bayesrisk's loader refuses (it loads only tensors and plain "
            "Python values); convert numpy arrays with torch.from_numpy(...) or .tolist() and numpy "
            "scalars with .item()") from None
    envelope = {
        "format": FORMAT_NAME,
        "kind": kind,
        "format_version": FORMAT_VERSION,
        "library_version": __version__,
        "sha256": hashlib.sha256(data).hexdigest(),
        "payload": torch.frombuffer(bytearray(data), dtype=torch.uint8),
    }
    out = io.BytesIO()
    torch.save(envelope, out)
    return atomic_write_bytes(out.getvalue(), path, overwrite=overwrite)


def load_checked(path, *, kind: str, map_location="cpu") -> dict:
    """Load a file written by :func:`save_checked`, verifying format, kind, version and checksum.

    Raises FileNotFoundError for a missing file and ValueError, naming the file and the
    problem, for anything that is not an intact bayesrisk file of this ``kind`` and a
    supported format version.
    """
    path = Path(path)
    if path.is_dir():
        hint = f"; did you mean {path / 'model.bayesrisk'}?" if (path / "model.bayesrisk").is_file() else ""
        raise IsADirectoryError(f"{path} is a directory, expected a bayesrisk file{hint}")
    if not path.is_file():
        raise FileNotFoundError(f"no bayesrisk file at {path}" if not path.exists()
                                else f"{path} is not a regular file, expected a bayesrisk file")
    try:
        envelope = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for damaged archives
        raise ValueError(f"{path} is not a readable bayesrisk file: {_why_unreadable(path, exc)}") from None
    if not isinstance(envelope, dict) or envelope.get("format") != FORMAT_NAME:
        raise ValueError(f"{path} is not a bayesrisk file (no 'format': 'bayesrisk' header)")
    if envelope.get("kind") != kind:
        raise ValueError(f"{path} holds a {envelope.get('kind')!r}, expected a {kind!r}")
    version = envelope.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION or version < 1:
        raise ValueError(
            f"{path} has format version {version!r} (written by bayesrisk "
            f"{envelope.get('library_version')}); this bayesrisk {__version__} reads version "
            f"1..{FORMAT_VERSION}. Upgrade bayesrisk to load it."
        )
    data = envelope["payload"].numpy().tobytes()
    if hashlib.sha256(data).hexdigest() != envelope.get("sha256"):
        raise ValueError(f"{path} is damaged: its checksum does not match its content")
    try:
        payload = torch.load(io.BytesIO(data), map_location=map_location, weights_only=True)
    except Exception as exc:
        raise ValueError(f"{path}: payload cannot be loaded safely: {_why_unreadable(None, exc)}") from None
    if not isinstance(payload, dict):
        raise ValueError(f"{path}: payload is a {type(payload).__name__}, expected a dict")
    payload["_library_version"] = envelope.get("library_version")
    return payload


_PLAIN = (str, bytes, int, float, bool, complex, type(None), torch.Tensor, torch.dtype, torch.device, torch.Size)


def _first_unsafe(value, where):
    """(path, value) of the first value in nested dicts/lists/tuples that is not a tensor or a
    plain Python value (numpy objects and other classes), or (None, None)."""
    if isinstance(value, dict):
        items = ((f"{where}[{k!r}]", v) for k, v in value.items())
    elif type(value) in (list, tuple):
        items = ((f"{where}[{i}]", v) for i, v in enumerate(value))
    elif isinstance(value, torch.Tensor) or type(value) in _PLAIN:  # exact types: np.float64 is a float
        return None, None
    else:
        return where, value
    for path, v in items:
        found = _first_unsafe(v, path)
        if found[0] is not None:
            return found
    return None, None


def _why_unreadable(path, exc) -> str:
    """A short reason for a failed ``torch.load``, without torch's advice to turn
    ``weights_only`` off (bayesrisk never loads pickled code)."""
    text = str(exc)
    if "Weights only load failed" in text or isinstance(exc, pickle.UnpicklingError):
        detail = next((line.strip().rstrip(".") for line in text.splitlines()
                       if "unsupported" in line.lower() and "weights_only" not in line), "")
        if path is not None and not _is_zip(path):
            return "not a torch archive (damaged or another format, e.g. text or an image)"
        return ("it holds pickled Python objects other than tensors and plain values, which bayesrisk "
                "refuses to load since loading them could run code" + (f" ({detail})" if detail else "")
                + "; it was not written by bayesrisk's save")
    if path is not None and not _is_zip(path):
        return "not a torch archive (damaged or another format, e.g. text or an image)"
    return f"damaged or truncated archive ({type(exc).__name__})"


def _is_zip(path) -> bool:
    try:
        with open(path, "rb") as fh:
            return fh.read(4) == b"PK\x03\x04"
    except OSError:
        return False
