"""Bounded reading of NumPy ``.npz`` archives (the model file and the checkpoint): no pickle, no
entry read unless asked for by name, and no array allocated before its size is known and accepted.

An ``.npz`` is a zip of ``.npy`` files. For each entry asked for, the zip's declared uncompressed
size and the ``.npy`` header (dtype, shape) are checked first: object, structured and sub-array
dtypes are refused, the declared size must equal header + shape x itemsize, and the caller's
expectations (dtype, shape, byte budget) are checked before a byte of data is decompressed. Data
is then read into a preallocated array of exactly that size (zip members stream, so a
decompression bomb cannot expand past the declared size) and the member's CRC is verified.
Errors are ``NpzError``; the formats turn them into one-line InputErrors naming the file. ``read_npy``
reads a bare ``.npy`` file the same way (a tiled build's held-out scans).
"""

from __future__ import annotations

import json
import math
import os
import re
import struct
import tokenize
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

# Kinds of array data the formats store: bool, signed / unsigned integers, floats, complex, unicode.
ALLOWED_KINDS = "biufcU"
MAX_HEADER_BYTES = 10_000
MAX_ENTRIES = 10_000


class NpzError(Exception):
    """Something in the archive is not what a well-formed file would hold."""


class PickledArrayError(NpzError):
    """An entry holds an object array: loading it would unpickle, which abhm never does."""


@dataclass(frozen=True)
class ArrayHeader:
    name: str
    dtype: np.dtype
    shape: tuple[int, ...]
    fortran: bool

    @property
    def nbytes(self) -> int:
        return math.prod(self.shape) * self.dtype.itemsize


class NpzReader:
    """An open ``.npz``; use as a context manager."""

    def __init__(self, path: Path, max_entries: int = MAX_ENTRIES) -> None:
        """``max_entries``: more is refused before any entry is read (a tiled model holds a few per tile)."""
        self.path = Path(path)
        try:
            self._zip = zipfile.ZipFile(self.path)
        except zipfile.BadZipFile as exc:
            raise NpzError(f"not a zip archive ({exc})") from None
        except (ValueError, EOFError, NotImplementedError, RuntimeError, OverflowError, struct.error) as exc:
            raise NpzError(f"unreadable zip archive ({exc})") from None
        names = self._zip.namelist()
        if len(names) > max_entries:
            self._zip.close()
            raise NpzError(f"{len(names)} entries in the archive, more than any abhm file holds")
        if len(set(names)) != len(names):
            self._zip.close()
            raise NpzError("the archive names an entry twice")
        self._infos = {info.filename: info for info in self._zip.infolist()}
        self._headers: dict[str, ArrayHeader] = {}

    def __enter__(self) -> "NpzReader":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._zip.close()

    @property
    def names(self) -> list[str]:
        """Entries holding arrays, without the ``.npy`` suffix."""
        return [n[:-4] for n in self._infos if n.endswith(".npy")]

    def has(self, name: str) -> bool:
        return f"{name}.npy" in self._infos

    def entries(self) -> list[str]:
        return list(self._infos)

    def _open(self, info: zipfile.ZipInfo) -> IO[bytes]:
        if info.flag_bits & 0x1:
            raise NpzError(f"entry {info.filename!r} is encrypted")
        try:
            return self._zip.open(info)
        except (NotImplementedError, RuntimeError, zipfile.BadZipFile, ValueError, zlib.error) as exc:
            raise NpzError(f"entry {info.filename!r} cannot be read ({exc})") from None

    def header(self, name: str) -> ArrayHeader:
        """The dtype and shape an entry declares, read without touching its data."""
        if name in self._headers:
            return self._headers[name]
        info = self._infos.get(f"{name}.npy")
        if info is None:
            raise NpzError(f"no array {name!r}")
        try:
            with self._open(info) as fp:
                header = _read_header(fp, name)
                offset = fp.tell()
        except (OSError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
            raise NpzError(f"array {name!r} cannot be read ({exc.__class__.__name__}: {exc})") from None
        if info.file_size != offset + header.nbytes:
            raise NpzError(f"array {name!r} declares {info.file_size} bytes, but its header says "
                           f"{header.dtype} {header.shape}, which is {offset + header.nbytes}")
        self._headers[name] = header
        return header

    def read(self, name: str, *, dtype: str | np.dtype | None = None, kinds: str | None = None,
             shape: tuple[int | None, ...] | None = None, max_bytes: int | None = None) -> np.ndarray:
        """The array ``name`` after checking its header against ``dtype`` (exact), ``kinds`` (dtype
        kinds allowed), ``shape`` (None matches any length on that axis) and ``max_bytes``."""
        header = self.header(name)
        if dtype is not None and header.dtype != np.dtype(dtype):
            raise NpzError(f"array {name!r} is {header.dtype}, expected {np.dtype(dtype)}")
        if kinds is not None and header.dtype.kind not in kinds:
            raise NpzError(f"array {name!r} has dtype {header.dtype}")
        if shape is not None and (len(shape) != len(header.shape)
                                  or any(e is not None and e != s for e, s in zip(shape, header.shape))):
            want = "(" + ", ".join("*" if e is None else str(e) for e in shape) + ("," if len(shape) == 1 else "") + ")"
            raise NpzError(f"array {name!r} has shape {header.shape}, expected {want}")
        if max_bytes is not None and header.nbytes > max_bytes:
            raise NpzError(f"array {name!r} declares {header.nbytes} bytes, more than the {max_bytes} it can hold")
        info = self._infos[f"{name}.npy"]
        buffer = bytearray(header.nbytes)
        view = memoryview(buffer)
        try:
            with self._open(info) as fp:
                _read_header(fp, name)
                filled = 0
                while filled < header.nbytes:
                    got = fp.readinto(view[filled:])  # type: ignore[attr-defined]  # a ZipExtFile has it
                    if not got:
                        raise NpzError(f"array {name!r} ends after {filled} of {header.nbytes} bytes")
                    filled += got
                if fp.read(1):  # also makes zipfile check the member's CRC
                    raise NpzError(f"array {name!r} holds more data than its header declares")
        except (OSError, EOFError, zipfile.BadZipFile, ValueError, zlib.error) as exc:
            raise NpzError(f"array {name!r} cannot be read ({exc.__class__.__name__}: {exc})") from None
        return np.frombuffer(buffer, dtype=header.dtype).reshape(header.shape, order="F" if header.fortran else "C")

    def read_json(self, name: str, *, max_chars: int, max_depth: int) -> Any:
        """The JSON document held as a 0-d unicode array ``name`` (as ``np.array(json_text)``)."""
        header = self.header(name)
        if header.dtype.kind != "U" or header.shape != ():
            raise NpzError(f"{name!r} is {header.dtype} {header.shape}, not a JSON string")
        if header.dtype.itemsize // 4 > max_chars:
            raise NpzError(f"{name!r} is {header.dtype.itemsize // 4} characters long, more than {max_chars}")
        text = str(self.read(name)[()])
        depth = json_depth(text)
        if depth > max_depth:
            raise NpzError(f"{name!r} is nested {depth} levels deep, more than {max_depth}")
        try:
            return json.loads(text)
        except (json.JSONDecodeError, RecursionError) as exc:
            raise NpzError(f"{name!r} is not valid JSON ({exc})") from None


def _read_header(fp: IO[bytes], name: str) -> ArrayHeader:
    try:
        version = np.lib.format.read_magic(fp)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fp, max_header_size=MAX_HEADER_BYTES)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fp, max_header_size=MAX_HEADER_BYTES)
        else:
            raise NpzError(f"array {name!r} has an unknown .npy version {version}")
    except NpzError:
        raise
    except (ValueError, TypeError, SyntaxError, tokenize.TokenError, OSError, EOFError, zlib.error) as exc:
        # tokenize.TokenError: numpy re-tokenises a header it cannot evaluate (a damaged byte can do that)
        raise NpzError(f"array {name!r} has a malformed .npy header ({str(exc).splitlines()[0] if str(exc) else exc!r})"
                       ) from None
    dtype = np.dtype(dtype)
    if dtype.hasobject:
        raise PickledArrayError(f"array {name!r} holds pickled (object) data, which abhm never loads")
    if dtype.fields is not None or dtype.subdtype is not None or dtype.kind not in ALLOWED_KINDS:
        raise NpzError(f"array {name!r} has dtype {dtype}, which abhm files never hold")
    if not all(isinstance(s, int) and s >= 0 for s in shape):
        raise NpzError(f"array {name!r} has a malformed shape {shape}")
    return ArrayHeader(name, dtype, tuple(int(s) for s in shape), bool(fortran))


_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"', re.DOTALL)


def json_depth(text: str) -> int:
    """How deeply arrays / objects nest in a JSON text (strings skipped), without parsing it."""
    data = np.frombuffer(_JSON_STRING.sub("", text).encode("utf-8", errors="replace"), dtype=np.uint8)
    if data.size == 0:
        return 0
    step = np.isin(data, (ord("["), ord("{"))).astype(np.int64) - np.isin(data, (ord("]"), ord("}")))
    return int(np.cumsum(step).max(initial=0))


def read_npy(path: Path, *, dtype: str | np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    """A bare ``.npy`` file, bounded as an archive's entry: the header is read and checked first
    (no object or structured dtypes, exactly ``dtype`` and ``shape``), then the file must hold
    exactly that many bytes, and only then is the data read."""
    with open(path, "rb") as fp:
        header = _read_header(fp, Path(path).name)
        offset = fp.tell()
        if header.dtype != np.dtype(dtype):
            raise NpzError(f"the array is {header.dtype}, expected {np.dtype(dtype)}")
        if header.shape != shape:
            raise NpzError(f"the array has shape {header.shape}, expected {shape}")
        size = os.fstat(fp.fileno()).st_size
        if size != offset + header.nbytes:
            raise NpzError(f"the file holds {size} bytes, its header declares {offset + header.nbytes}")
        data = fp.read(header.nbytes)
    return np.frombuffer(data, dtype=header.dtype).reshape(header.shape, order="F" if header.fortran else "C")
