"""Training checkpoints without pickle: a nested state as plain arrays plus one JSON skeleton
(spec: formats/checkpoint.md).

``save_checkpoint(path, state)`` takes any nesting of dicts (str or int keys), lists, tuples, torch
tensors, numpy arrays and scalars, bool, int, float, str and None. Every tensor or array becomes an
entry ``a<i>.npy`` of an ``.npz``; the structure goes to the JSON entry ``skeleton`` with each array
replaced by a tag naming its entry. ``load_checkpoint`` reads it back with the bounded reader of the
model file (no pickle, an entry the skeleton does not name refused unread, sizes checked before
anything is decompressed), so a checkpoint can hold numbers and nothing that runs. What the state
must hold is the trainer's to check (``abhm_cli.train.check_state``). Anything else, a truncated
or random file, an old ``torch.save`` pickle, is ``InputError`` (exit 3) naming the file.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from abhm_cli.atomic import atomic_path
from abhm_cli.errors import InputError
from abhm_cli.formats.npz_reader import NpzError, NpzReader
from abhm_cli.limits import require_memory

FORMAT = "abhm-checkpoint"
VERSION = 1
SKELETON = "skeleton"
MAX_SKELETON_CHARS = 16 << 20
MAX_DEPTH = 64
# Array data kinds a checkpoint holds: bool, integers, floats, complex.
ARRAY_KINDS = "biufc"
OLD_FORMAT = ("an old-format checkpoint (a torch pickle); abhm never unpickles, which could run code: "
              "start over with --force")


class _Encoder:
    def __init__(self) -> None:
        self.arrays: dict[str, np.ndarray] = {}

    def _array(self, tag: str, array: np.ndarray) -> dict[str, str]:
        if array.dtype.kind not in ARRAY_KINDS or array.dtype.fields is not None:
            raise TypeError(f"checkpoint arrays hold numbers or booleans, not {array.dtype}")
        name = f"a{len(self.arrays)}"
        self.arrays[name] = np.array(array, order="C", copy=True)  # keeps 0-d arrays 0-d
        return {tag: name}

    def encode(self, value: Any) -> Any:
        if value is None or isinstance(value, (bool, str)):
            return value
        if isinstance(value, int):
            return value
        if isinstance(value, float):
            return value if math.isfinite(value) else {"__float__": repr(value)}
        if isinstance(value, torch.Tensor):
            tensor = value.detach().cpu()
            try:
                array = tensor.numpy()
            except TypeError:
                raise TypeError(f"checkpoint tensors need a numpy dtype, not {tensor.dtype}") from None
            return self._array("__tensor__", array)
        if isinstance(value, np.ndarray):
            return self._array("__array__", value)
        if isinstance(value, np.generic):
            return self._array("__scalar__", np.asarray(value))
        if isinstance(value, tuple):
            return {"__tuple__": [self.encode(v) for v in value]}
        if isinstance(value, list):
            return [self.encode(v) for v in value]
        if isinstance(value, dict):
            if all(isinstance(k, str) and not k.startswith("__") for k in value):
                return {k: self.encode(v) for k, v in value.items()}
            if all(isinstance(k, (str, int)) and not isinstance(k, bool) for k in value):
                return {"__dict__": [[k, self.encode(v)] for k, v in value.items()]}
            raise TypeError("checkpoint dict keys must be str or int")
        raise TypeError(f"a checkpoint cannot hold {type(value).__name__}")


def save_checkpoint(path: Path, state: Any) -> None:
    """Write ``state`` atomically (fsynced, then renamed) as a pickle-free checkpoint."""
    encoder = _Encoder()
    skeleton = encoder.encode(state)
    text = json.dumps({"format": FORMAT, "version": VERSION, "state": skeleton}, allow_nan=False,
                      separators=(",", ":"))
    entries = {**encoder.arrays, SKELETON: np.array(text)}
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            np.savez(handle, **entries)  # type: ignore[arg-type]  # uncompressed: written every few hundred steps, read once


class _Decoder:
    def __init__(self, npz: NpzReader, max_bytes: int | None) -> None:
        self.npz = npz
        self.max_bytes = max_bytes
        self.used: set[str] = set()

    def check_sizes(self, node: Any) -> int:
        """Total bytes of the arrays the skeleton names (from their headers), each named once."""
        names = list(_array_names(node))
        if len(set(names)) != len(names):
            raise NpzError("the skeleton names an array twice")
        named = {SKELETON, *(n for n in names if isinstance(n, str))}
        for entry in self.npz.entries():  # a checkpoint holds its skeleton and the arrays it names, nothing else
            if not (entry.endswith(".npy") and entry[:-4] in named):
                raise NpzError(f"entry {entry!r} is not part of the checkpoint (its skeleton does not name it)")
        total = 0
        for name in names:
            if not isinstance(name, str) or not name.startswith("a") or not self.npz.has(name):
                raise NpzError(f"the skeleton names a missing array {name!r}")
            header = self.npz.header(name)
            if header.dtype.kind not in ARRAY_KINDS:
                raise NpzError(f"array {name!r} has dtype {header.dtype}")
            total += header.nbytes
        if self.max_bytes is not None and total > self.max_bytes:
            raise NpzError(f"its arrays declare {total} bytes, more than the {self.max_bytes} a checkpoint of "
                           f"this model can hold")
        return total

    def decode(self, node: Any) -> Any:
        if node is None or isinstance(node, (bool, int, float, str)):
            return node
        if isinstance(node, list):
            return [self.decode(v) for v in node]
        if not isinstance(node, dict):
            raise NpzError(f"unexpected {type(node).__name__} in the skeleton")
        tags = [k for k in node if k.startswith("__")]
        if not tags:
            return {k: self.decode(v) for k, v in node.items()}
        if len(node) != 1:
            raise NpzError(f"malformed tag {tags[0]!r} in the skeleton")
        tag, inner = next(iter(node.items()))
        if tag in ("__tensor__", "__array__", "__scalar__"):
            array = self.npz.read(inner, kinds=ARRAY_KINDS)
            if tag == "__tensor__":
                return torch.from_numpy(np.array(array, order="C", copy=True))
            return array[()] if tag == "__scalar__" else array
        if tag == "__tuple__" and isinstance(inner, list):
            return tuple(self.decode(v) for v in inner)
        if tag == "__dict__" and isinstance(inner, list):
            out: dict[Any, Any] = {}
            for pair in inner:
                if not (isinstance(pair, list) and len(pair) == 2 and isinstance(pair[0], (str, int))
                        and not isinstance(pair[0], bool)):
                    raise NpzError("malformed dict entry in the skeleton")
                out[pair[0]] = self.decode(pair[1])
            return out
        if tag == "__float__" and inner in ("nan", "inf", "-inf"):
            return float(inner)
        raise NpzError(f"unknown tag {tag!r} in the skeleton")


def _array_names(node: Any) -> Any:
    if isinstance(node, list):
        for v in node:
            yield from _array_names(v)
    elif isinstance(node, dict):
        if len(node) == 1:
            tag, inner = next(iter(node.items()))
            if tag in ("__tensor__", "__array__", "__scalar__"):
                yield inner
                return
        for v in node.values():
            yield from _array_names(v)


def _sniff(path: Path) -> bytes:
    with open(path, "rb") as handle:
        return handle.read(4)


def load_checkpoint(path: Path, *, max_bytes: int | None = None) -> Any:
    """The state saved by ``save_checkpoint``. ``max_bytes`` bounds the arrays' total size (the
    caller knows its model's); InputError for anything that is not such a checkpoint."""
    path = Path(path)
    try:
        head = _sniff(path)
    except OSError as exc:
        raise InputError.from_os_error(path, exc) from None
    if head[:1] == b"\x80":
        raise InputError(path, "not an abhm checkpoint: a Python pickle, which abhm never loads")
    try:
        with NpzReader(path) as npz:
            if any(e.endswith("data.pkl") for e in npz.entries()):
                raise InputError(path, OLD_FORMAT)
            if not npz.has(SKELETON):
                raise InputError(path, "not an abhm checkpoint (no skeleton entry)")
            doc = npz.read_json(SKELETON, max_chars=MAX_SKELETON_CHARS, max_depth=MAX_DEPTH)
            if not (isinstance(doc, dict) and doc.get("format") == FORMAT and "state" in doc):
                raise InputError(path, "not an abhm checkpoint (its skeleton is not one)")
            version = doc.get("version")
            if not (isinstance(version, int) and not isinstance(version, bool) and 1 <= version <= VERSION):
                raise InputError(path, f"checkpoint version {version!r} is not one this abhm reads ({VERSION})")
            decoder = _Decoder(npz, max_bytes)
            total = decoder.check_sizes(doc["state"])
            require_memory(total, "loading this checkpoint", "use a machine with more memory", path=path,
                           error=InputError)
            return decoder.decode(doc["state"])
    except OSError as exc:
        raise InputError.from_os_error(path, exc) from None
    except NpzError as exc:
        raise InputError(path, f"corrupt checkpoint: {exc}") from None
