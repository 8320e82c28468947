"""Artifact files: a parameter tree as flax msgpack with a JSON file beside it, one convention.

Every trained thing the project hands from one run to another is written this way: the
pretrained temporal stack (``temporal_stack.msgpack`` + ``temporal_stack.json``), a learned
perception system (``params.msgpack`` + ``config.json``) and the online introspector
(``introspector.msgpack`` + ``introspector.json``). Each owner module names its own files and
checks what it reads against what it expects; this module only writes and reads the pair:

* :func:`save_artifact` writes both files to temporary names and renames them, so a killed run
  never leaves a half-written artifact under the real name; array leaves are stored as NumPy
  arrays, other leaves (strings, numbers) as they are. The JSON is ``indent=2, sort_keys``.
* :func:`load_artifact` reads them back; a missing file raises :class:`MissingArtifactError`
  (also a ``FileNotFoundError``), an unreadable one :class:`ArtifactError`; both name the file.

Owners raise :class:`ArtifactError` (or a subclass of it) for their own checks, so a caller
catching ``ArtifactError`` sees every artifact problem, each naming its file.

Also here, because every run needs them: :func:`load_data_pickle`, which reads a pickled weight
file (``bvlc_alexnet.npy``) through a restricted unpickler that runs nothing from the file;
:func:`ensure_writable_dir`, which checks a run folder can be written before any work starts;
and :func:`storage_error` / :func:`describe_storage_error`, which find a full disk or a
read-only folder behind any error and say it in one line (:func:`introspect_jax.cli.main_guard`).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import pickle
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np


class ArtifactError(ValueError):
    """An artifact file that is unreadable or does not match what reads it (the message names
    the file)."""


class MissingArtifactError(ArtifactError, FileNotFoundError):
    """An artifact file that does not exist (the message names it and what writes it)."""


def _numpy_leaves(tree: Any) -> Any:
    import jax

    return jax.tree.map(lambda x: np.asarray(x) if hasattr(x, "shape") else x, tree)


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def save_artifact(
    directory: str | os.PathLike,
    tree: Any,
    meta: Mapping[str, Any],
    *,
    params_file: str,
    meta_file: str,
) -> Path:
    """Writes ``tree`` to ``directory/params_file`` (msgpack) and ``meta`` beside it (JSON).

    Args:
      directory: the folder (created when missing).
      tree: a pytree of arrays (JAX or NumPy) and plain values.
      meta: a JSON-serialisable mapping (configs as ``Config.to_dict()``).
      params_file, meta_file: the two file names (the owner module's constants).
    Returns:
      The path of the parameter file.
    """
    from flax import serialization

    folder = Path(directory)
    folder.mkdir(parents=True, exist_ok=True)
    blob = serialization.msgpack_serialize(_numpy_leaves(tree))
    _write_atomic(folder / params_file, blob)
    text = json.dumps(dict(meta), indent=2, sort_keys=True)
    _write_atomic(folder / meta_file, text.encode("utf-8"))
    return folder / params_file


def read_meta(path: str | os.PathLike, *, written_by: str = "") -> dict[str, Any]:
    """The JSON object in ``path``.

    Raises:
      MissingArtifactError: no such file (``written_by`` says what writes it).
      ArtifactError: not JSON, or not an object.
    """
    path = Path(path)
    if not path.is_file():
        hint = f" ({written_by})" if written_by else ""
        raise MissingArtifactError(f"{path} does not exist{hint}")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ArtifactError(f"{path}: unreadable ({e})") from e
    if not isinstance(data, dict):
        raise ArtifactError(f"{path}: expected a JSON object")
    return data


def read_tree(path: str | os.PathLike, *, written_by: str = "") -> Any:
    """The msgpack tree in ``path`` (NumPy arrays and plain values).

    Raises:
      MissingArtifactError: no such file.
      ArtifactError: not a msgpack tree.
    """
    from flax import serialization

    path = Path(path)
    if not path.is_file():
        hint = f" ({written_by})" if written_by else ""
        raise MissingArtifactError(f"{path} does not exist{hint}")
    try:
        return serialization.msgpack_restore(path.read_bytes())
    except Exception as e:  # noqa: BLE001 - any decoding error, named
        raise ArtifactError(f"{path}: unreadable ({e})") from e


def load_artifact(
    directory: str | os.PathLike,
    *,
    params_file: str,
    meta_file: str,
    written_by: str = "",
) -> tuple[Any, dict[str, Any], Path]:
    """Reads :func:`save_artifact`'s pair from ``directory`` (or from the parameter file's
    folder when ``directory`` is that file).

    Returns:
      ``(tree, meta, params_path)``; the meta is read first, so a mismatch the owner finds in
      it is reported before the (larger) parameter file is decoded.
    Raises:
      MissingArtifactError / ArtifactError: as :func:`read_meta` and :func:`read_tree`.
    """
    path = Path(directory)
    folder = path if not path.is_file() else path.parent
    pfile = folder / params_file if not path.is_file() else path
    meta = read_meta(folder / meta_file, written_by=written_by)
    return read_tree(pfile, written_by=written_by), meta, pfile


# ---------------------------------------------------------------------------------------------
# Pickled weight files, read without running code.


class UnsafePickleError(ArtifactError):
    """A pickle that asks for something other than plain data (the message names the file and
    the refused class); nothing it holds was run."""


class _Refused(pickle.UnpicklingError):
    """Something the restricted unpickler does not build (becomes an UnsafePickleError)."""


class _NdarrayName:
    """What ``numpy.ndarray`` resolves to: a name ``_reconstruct`` accepts, not the class (a
    pickle calling ``numpy.ndarray(shape, object, buffer)`` itself builds an object array from
    raw bytes, forged pointers)."""

    def __call__(self, *args, **kwargs):
        raise _Refused("a direct call of numpy.ndarray")


_NDARRAY = _NdarrayName()


def _reconstruct(cls, shape=None, typecode=None, *rest):
    # numpy writes exactly _reconstruct(ndarray, (0,), b"b") and then BUILDs the array's state
    # (whose dtype comes through _dtype); any other form (a buffer, another class) is refused.
    if cls is not _NDARRAY:
        raise _Refused(f"array reconstruction of {cls!r} (only numpy.ndarray)")
    if rest or typecode not in (b"b", "b") or not isinstance(shape, tuple):
        raise _Refused("numpy array reconstruction other than numpy's own (0,), b'b'")
    if not all(isinstance(n, int) and 0 <= n < 2**31 for n in shape):
        raise _Refused(f"numpy array reconstruction of shape {shape!r}")
    return np.ndarray.__new__(np.ndarray, shape, "b")


def _latin1(text, encoding="latin1"):
    # Python 3 writes bytes into a protocol-2 pickle as _codecs.encode(text, "latin1").
    if str(encoding).lower().replace("-", "") != "latin1" or not isinstance(text, str):
        raise _Refused(f"_codecs.encode with encoding {encoding!r}")
    return text.encode("latin1")


def _dtype(spec, align=False, copy=False):
    # numpy pickles a dtype as numpy.dtype(spec, align, copy) plus a BUILD of its state. The
    # real dtype would be built afresh (copy) and then take any state, including flags that
    # turn an object dtype into a "plain" one (a forged pointer array). Only a plain spec
    # string is admitted, and numpy's own shared instance is returned (its state is fixed).
    if not isinstance(spec, str):
        raise _Refused(f"numpy.dtype of {type(spec).__name__} {spec!r}")
    d = np.dtype(spec)
    if d.kind not in "biufcO" or d.fields is not None or d.subdtype is not None:
        raise _Refused(f"numpy.dtype {spec!r} (plain numbers and objects only)")
    if d is not np.dtype(d.str):  # not a shared instance: e.g. a byte order not native
        raise _Refused(f"numpy.dtype {spec!r} (native byte order only)")
    return d


def _check_plain(obj, path: str, depth: int = 0) -> None:
    """Refuses arrays whose dtype is not a plain one (a second guard behind ``_dtype``)."""
    if depth > 64:
        raise UnsafePickleError(f"{path}: nesting deeper than 64")
    if isinstance(obj, np.ndarray | np.generic):
        d = obj.dtype
        if d.fields is not None or d.subdtype is not None or d.hasobject != (d.kind == "O"):
            raise UnsafePickleError(f"{path}: an array of a forged dtype {d!r}")
        if d.kind == "O" and isinstance(obj, np.ndarray):
            for x in obj.flat:
                _check_plain(x, path, depth + 1)
    elif isinstance(obj, Mapping):
        for k, v in obj.items():
            _check_plain(k, path, depth + 1)
            _check_plain(v, path, depth + 1)
    elif isinstance(obj, list | tuple):
        for v in obj:
            _check_plain(v, path, depth + 1)


def _scalar(dtype, *args):
    from numpy._core.multiarray import scalar

    if not isinstance(dtype, np.dtype) or dtype.hasobject:
        raise _Refused(f"numpy scalar of dtype {dtype!r}")
    return scalar(dtype, *args)


# What a pickled dict of numpy arrays (bvlc_alexnet.npy: Python 2's np.save of a dict, or
# Python 3's) names: array reconstruction, dtypes, and nothing else. Dicts, lists, tuples,
# strings, numbers and booleans are pickle opcodes of their own and need no class.
_SAFE_GLOBALS = {
    **{
        (m, "_reconstruct"): _reconstruct
        for m in ("numpy.core.multiarray", "numpy._core.multiarray")
    },
    **{(m, "scalar"): _scalar for m in ("numpy.core.multiarray", "numpy._core.multiarray")},
    ("numpy", "ndarray"): _NDARRAY,
    ("numpy", "dtype"): _dtype,
    ("_codecs", "encode"): _latin1,
    ("collections", "OrderedDict"): dict,
}


class _DataUnpickler(pickle.Unpickler):
    def __init__(self, file, path: str):
        super().__init__(file, encoding="latin1")  # Python 2 strings (the Caffe conversion's)
        self._path = path

    def find_class(self, module: str, name: str):
        fn = _SAFE_GLOBALS.get((module, name))
        if fn is None:
            raise UnsafePickleError(
                f"{self._path}: refused to load {module}.{name}: a weight pickle may hold only "
                "numpy arrays and dtypes, dicts, lists, tuples, strings and numbers (nothing in "
                "the file was run)"
            )
        return fn


def load_data_pickle(path: str | os.PathLike) -> Any:
    """Reads a pickle of plain data, or a ``.npy`` holding one (``np.save`` of a dict), without
    running any code from it.

    A restricted unpickler admits numpy arrays and dtypes, dicts, lists, tuples, strings and
    numbers, and refuses any other class before it is looked up, so nothing in the file is
    imported or called; Python 2 pickles are read with ``encoding="latin1"``. A ``.npy`` of a
    non-object dtype is read by ``np.load(allow_pickle=False)``.

    Returns:
      The unpickled object (a ``.npy`` gives its 0-d object array; ``.item()`` is the dict).
    Raises:
      MissingArtifactError: no such file. UnsafePickleError: a refused class (named).
      ArtifactError: a truncated or corrupt file.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise MissingArtifactError(f"{path}: file not found")
    try:
        with open(path, "rb") as f:
            if f.read(6) == b"\x93NUMPY":
                f.seek(0)
                version = np.lib.format.read_magic(f)
                if version == (1, 0):
                    _, _, dtype = np.lib.format.read_array_header_1_0(f)
                elif version == (2, 0):
                    _, _, dtype = np.lib.format.read_array_header_2_0(f)
                else:
                    raise ArtifactError(f"{path}: .npy format version {version} not supported")
                if not dtype.hasobject:
                    f.seek(0)
                    return np.load(f, allow_pickle=False)
            else:
                f.seek(0)
            obj = _DataUnpickler(f, path).load()
        _check_plain(obj, path)
        return obj
    except ArtifactError:
        raise
    except _Refused as e:
        raise UnsafePickleError(
            f"{path}: refused to build {e} (nothing in the file was run)"
        ) from e
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError) as e:
        raise ArtifactError(f"{path}: not a readable pickle of arrays ({e})") from e


# ---------------------------------------------------------------------------------------------
# Folders a run writes into, and the one-line report of a failed write.


class FolderError(OSError):
    """A folder a run must write into that cannot be used (the message names it, one line)."""


# errno values that mean "this folder cannot take the write", reported in one line.
_STORAGE_ERRNOS = {errno.ENOSPC, errno.EROFS, errno.EACCES, errno.EPERM, errno.EDQUOT}


def ensure_writable_dir(path: str | os.PathLike, what: str = "workdir") -> Path:
    """Creates ``path`` if needed and checks a file can be written there, before any work.

    Raises:
      FolderError: one line naming ``what`` and the folder: a part of the path is a file, the
        folder cannot be created, or it is read-only or full.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise FolderError(f"{what} {p}: exists and is a file, not a folder")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        parent = next((q for q in p.parents if q.exists() and not q.is_dir()), p)
        raise FolderError(f"{what} {p}: {parent} is a file, not a folder") from None
    except OSError as e:
        raise FolderError(f"{what} {p}: cannot create the folder ({e.strerror})") from None
    probe = p / f".write_test.{os.getpid()}"
    try:
        with open(probe, "wb") as f:
            f.write(b"\0" * 4096)
            f.flush()
            os.fsync(f.fileno())
    except OSError as e:
        raise FolderError(f"{what} {p}: cannot write there ({e.strerror})") from None
    finally:
        with contextlib.suppress(OSError):
            probe.unlink()
    return p


# How libraries that do not raise OSError say it (tensorstore, under orbax: "RESOURCE_EXHAUSTED:
# ... local file "/run/ckpt/3...": ... No space left on device [os_error_code='28']").
_STORAGE_TEXT = {
    errno.ENOSPC: ("No space left on device", "os_error_code='28'"),
    errno.EROFS: ("Read-only file system", "os_error_code='30'"),
    errno.EDQUOT: ("Disk quota exceeded", "os_error_code='122'"),
}
_QUOTED_PATH = re.compile(r'"(/[^"]+)"')


def storage_error(exc: BaseException) -> OSError | None:
    """The ``OSError`` behind ``exc`` (itself or in its cause/context chain, e.g. inside an
    orbax or tensorboard error) that says the disk is full, read-only or not ours; an error
    whose message says so (tensorstore's) is turned into one, naming the first path quoted in
    it. None for any other error."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, FolderError):
            return exc
        if isinstance(exc, OSError) and exc.errno in _STORAGE_ERRNOS:
            # A permission error is about our files only when it names one (not a socket).
            if exc.errno not in (errno.EACCES, errno.EPERM) or exc.filename:
                return exc
        text = str(exc)
        for code, needles in _STORAGE_TEXT.items():
            if any(n in text for n in needles):
                path = _QUOTED_PATH.search(text)
                return OSError(code, os.strerror(code), path.group(1) if path else None)
        exc = exc.__cause__ or (None if exc.__suppress_context__ else exc.__context__)
    return None


def describe_storage_error(err: OSError) -> str:
    """One line for a storage error: the file or folder, and what the system said."""
    if isinstance(err, FolderError) or err.errno is None:
        return str(err)
    where = err.filename or "a file or folder of the run"
    return f"{where}: {err.strerror or os.strerror(err.errno)} (errno {err.errno})"
