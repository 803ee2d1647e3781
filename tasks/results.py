"""Task results that cannot run code: JSON of the pydantic artifacts, read back only when we wrote them.

Prefect picks the deserializer from the metadata *inside* each result file (``pickle`` by default,
or ``json`` whose ``jsonlib`` / ``object_decoder`` are import paths named in the file), and it reads
a cached record in ``ResultStore.exists`` before any task runs. So a hostile file in the result
folder would run code on the next run whatever serializer the task asks for. Two guards:

* ``ResultJSONSerializer`` (type ``bim-align-json``) writes plain JSON; on reading it builds only
  pydantic models defined in ``bim_align``/``tasks``, ``pathlib.Path`` and known exception types,
  and never imports a module outside the package.
* ``trusted_key`` runs in the cache-key function, i.e. before Prefect looks the key up: a record
  under the key that is not JSON naming exactly that serializer (a pickle, a ``json`` record with
  another decoder, raw bytes) is moved aside into ``quarantine/`` (local storage) or stepped over
  (a storage block), so Prefect finds no cached result and the stage runs again.

The local result folder is private (0700); ``result_storage_for`` makes it.
"""

from __future__ import annotations

import builtins
import importlib
import json
import os
import time
from pathlib import Path
from typing import Any

from prefect._internal.compatibility.blocks import call_explicitly_sync_block_method
from prefect.filesystems import LocalFileSystem
from prefect.logging import get_logger
from prefect.serializers import Serializer
from pydantic import BaseModel, Field

from bim_align.private_folder import private_folder
from bim_align.run_folder import RunFolder

SERIALIZER_TYPE = "bim-align-json"
_MODEL, _PATH, _ERROR = "__bim_align_model__", "__bim_align_path__", "__bim_align_error__"
# Packages whose pydantic models and exceptions may be rebuilt from a result file.
_TRUSTED_PACKAGES = ("bim_align", "tasks")

logger = get_logger("bim_align.results")


class UntrustedResultError(ValueError):
    """A result file that this package did not write (or that was altered) was refused."""


def _qualname(obj_type: type) -> str:
    return f"{obj_type.__module__}:{obj_type.__qualname__}"


def _encode(obj: Any) -> Any:
    if isinstance(obj, BaseModel):
        if not obj.__class__.__module__.split(".")[0] in _TRUSTED_PACKAGES:
            raise TypeError(
                f"{_qualname(type(obj))} is not a bim_align model; return an artifact or plain data"
            )
        return {_MODEL: _qualname(type(obj)), "data": obj.model_dump(mode="json")}
    if isinstance(obj, Path):
        return {_PATH: str(obj)}
    if isinstance(obj, BaseException):
        return {_ERROR: _qualname(type(obj)), "message": str(obj)}
    item = getattr(obj, "item", None)  # numpy scalars
    if callable(item) and getattr(obj, "shape", None) == ():
        return item()
    raise TypeError(
        f"a task result of type {type(obj).__name__} cannot be stored as JSON; "
        "tasks return artifacts and plain data, never arrays"
    )


def _trusted_class(name: str) -> type | None:
    """The class ``module:qualname`` when it lives in this package (or builtins); never imports others."""
    module_name, _, qual = name.partition(":")
    if module_name == "builtins":
        obj: Any = builtins
    elif module_name.split(".")[0] in _TRUSTED_PACKAGES:
        try:
            obj = importlib.import_module(module_name)
        except ImportError:
            return None
    else:
        return None
    for part in qual.split("."):
        obj = getattr(obj, part, None)
    return obj if isinstance(obj, type) and obj.__module__ == module_name else None


def _decode(d: dict[str, Any]) -> Any:
    if _MODEL in d:
        cls = _trusted_class(str(d[_MODEL]))
        if cls is None or not issubclass(cls, BaseModel):
            raise UntrustedResultError(f"result names the type {d[_MODEL]!r}, which is not a bim_align model")
        return cls.model_validate(d.get("data"))
    if _PATH in d:
        return Path(str(d[_PATH]))
    if _ERROR in d:
        cls = _trusted_class(str(d[_ERROR]))
        message = str(d.get("message", ""))
        if cls is not None and issubclass(cls, BaseException):
            try:
                return cls(message)
            except TypeError:  # an exception type with a different constructor
                pass
        return RuntimeError(f"{d[_ERROR]}: {message}")
    return d


class ResultJSONSerializer(Serializer):
    """JSON results: artifacts by their class in ``bim_align``, nothing that can name code elsewhere."""

    type: str = Field(default=SERIALIZER_TYPE, frozen=True)

    def dumps(self, obj: Any) -> bytes:
        return json.dumps(obj, default=_encode).encode()

    def loads(self, blob: bytes) -> Any:
        return json.loads(blob.decode(), object_hook=_decode)


def is_trusted_record(content: bytes) -> bool:
    """True when ``content`` is a Prefect result record written by ``ResultJSONSerializer``."""
    try:
        doc = json.loads(content)
    except (ValueError, UnicodeDecodeError):
        return False
    meta = doc.get("metadata") if isinstance(doc, dict) else None
    return (
        isinstance(meta, dict)
        and meta.get("serializer") == {"type": SERIALIZER_TYPE}
        and isinstance(doc.get("result"), str)
    )


def _storage_folder(storage: Any) -> Path | None:
    """The local folder of a task's result storage (a path, a local-file-system block, or the default)."""
    if storage is None:
        from prefect.results import get_default_result_storage

        storage = get_default_result_storage(_sync=True)
    if isinstance(storage, Path):
        return storage.expanduser().resolve()
    if isinstance(storage, LocalFileSystem):
        return Path(storage.basepath or ".").expanduser().resolve()
    return None  # a block slug ("s3-bucket/name", Prefect loads strings as blocks) or another block


def _read_block(storage: Any, key: str) -> bytes | None:
    from prefect.blocks.core import Block

    block = Block.load(storage, _sync=True) if isinstance(storage, str) else storage
    try:
        return call_explicitly_sync_block_method(block, "read_path", (key,), {})
    except Exception:  # noqa: BLE001 - missing object (each storage raises its own type)
        return None


def trusted_key(storage: Any, key: str) -> str:
    """The cache key to use for ``key``: itself when nothing, or a bim-align record, is stored under it.

    An untrusted local file is moved to ``<storage>/../quarantine/`` (kept for inspection, never
    read); with a storage block the next free ``key-rN`` is used instead.
    """
    folder = _storage_folder(storage)
    if folder is not None:
        path = folder / key
        if not path.is_file() and not path.is_symlink():
            return key
        try:
            content = path.read_bytes()
        except OSError:
            content = b""
        if not path.is_symlink() and is_trusted_record(content):
            return key
        quarantine = private_folder(folder.parent / "quarantine")
        dest = quarantine / f"{key}.{time.strftime('%Y%m%dT%H%M%S')}.{os.getpid()}"
        os.replace(path, dest)
        logger.warning(
            "result file %s was not written by bim-align; moved to %s, the stage runs again", path, dest
        )
        return key
    for n in range(8):
        candidate = key if n == 0 else f"{key}-r{n}"
        content = _read_block(storage, candidate)
        if content is None or is_trusted_record(content):
            if n:
                logger.warning(
                    "result %s in %s was not written by bim-align; using %s", key, storage, candidate
                )
            return candidate
    raise UntrustedResultError(
        f"result storage {storage} holds untrusted records under {key} and 7 successors; clean the storage"
    )


def result_storage_for(where: RunFolder | str | Path, configured: str | None = None) -> str | Path:
    """The run's result storage: the Prefect storage block slug ``configured`` (e.g.
    ``s3-bucket/bim-align``) or ``<where>/.prefect/results``, created private (0700)."""
    if configured:
        return configured
    root = where.root if isinstance(where, RunFolder) else Path(where).resolve()
    private_folder(root / ".prefect")
    return private_folder(root / ".prefect" / "results")
