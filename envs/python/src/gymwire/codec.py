"""The clients' conversions between NumPy/Gymnasium objects and the gymwire v1 wire messages
(the server's are the Rust core's, ``envs/python/rust/src/convert.rs``, with the same rules).

Tensors travel as raw little-endian bytes plus dtype and shape, so decoding is one
``numpy.frombuffer`` per tensor, never a per-element loop. Dtypes are kept exactly: a float32
array is sent as float32 and comes back as float32.

Decoding is space-aware where a space is known (an observation of a Box is always an
``ndarray``, of a Discrete a NumPy integer scalar unless the env returned a Python int) and
generic otherwise (``info``: values come back as the type they went as). :func:`to_action`
checks a user's action as a local env of the space would.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium import spaces

from gymwire.errors import InvalidArgument
from gymwire.v1 import space_pb2, tensor_pb2

_PB_TO_NUMPY: dict[int, np.dtype] = {
    tensor_pb2.DTYPE_BOOL: np.dtype(np.bool_),
    tensor_pb2.DTYPE_INT8: np.dtype("<i1"),
    tensor_pb2.DTYPE_INT16: np.dtype("<i2"),
    tensor_pb2.DTYPE_INT32: np.dtype("<i4"),
    tensor_pb2.DTYPE_INT64: np.dtype("<i8"),
    tensor_pb2.DTYPE_UINT8: np.dtype("<u1"),
    tensor_pb2.DTYPE_UINT16: np.dtype("<u2"),
    tensor_pb2.DTYPE_UINT32: np.dtype("<u4"),
    tensor_pb2.DTYPE_UINT64: np.dtype("<u8"),
    tensor_pb2.DTYPE_FLOAT16: np.dtype("<f2"),
    tensor_pb2.DTYPE_FLOAT32: np.dtype("<f4"),
    tensor_pb2.DTYPE_FLOAT64: np.dtype("<f8"),
}
# Keyed by dtype object: a dict lookup is the whole cost on the hot path (native-order dtypes
# compare and hash equal to their little-endian spelling on this little-endian wire).
_NUMPY_TO_PB: dict[np.dtype, int] = {dt: pb for pb, dt in _PB_TO_NUMPY.items()}
_F64 = tensor_pb2.DTYPE_FLOAT64
_I64 = tensor_pb2.DTYPE_INT64
_BOOL = tensor_pb2.DTYPE_BOOL


def dtype_to_pb(dtype: np.dtype | type) -> int:
    """The wire enum for a NumPy dtype.

    Raises:
        InvalidArgument: the dtype has no wire equivalent (e.g. complex, object).
    """
    pb = _NUMPY_TO_PB.get(dtype) if isinstance(dtype, np.dtype) else None
    if pb is None:
        dt = np.dtype(dtype).newbyteorder("<")
        pb = _NUMPY_TO_PB.get(dt)
        if pb is None:
            raise InvalidArgument(f"dtype {dt} cannot travel on the wire; expected bool, (u)int8..64 or float16/32/64")
    return pb


def dtype_from_pb(n: int) -> np.dtype:
    """The NumPy dtype for a wire enum number.

    Raises:
        InvalidArgument: the number is DTYPE_UNSPECIFIED or unknown.
    """
    try:
        return _PB_TO_NUMPY[n]
    except KeyError:
        raise InvalidArgument(
            f"dtype {n} is not a valid DType; expected one of bool, int8..int64, uint8..uint64, float16/32/64"
        ) from None


def tensor_to_pb(a: np.ndarray | np.generic) -> tensor_pb2.Tensor:
    """Encodes an array (one memcpy into the message)."""
    arr = a if isinstance(a, np.ndarray) else np.asarray(a)
    pb = dtype_to_pb(arr.dtype)
    if arr.dtype.byteorder == ">":
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    # tobytes() writes C order whatever the array's layout.
    return tensor_pb2.Tensor(dtype=pb, shape=arr.shape, data=arr.tobytes())


def tensor_from_pb(t: tensor_pb2.Tensor) -> np.ndarray:
    """Decodes a tensor into a new, writable array of its exact dtype.

    Raises:
        InvalidArgument: unknown dtype or a byte count that does not match the shape.
    """
    dt = dtype_from_pb(t.dtype)
    shape = tuple(t.shape)
    n = math.prod(shape)
    if len(t.data) != n * dt.itemsize:
        raise InvalidArgument(
            f"tensor of dtype {dt} and shape {shape} needs {n * dt.itemsize} bytes, got {len(t.data)}"
        )
    arr = np.frombuffer(t.data, dtype=dt).reshape(shape).copy()
    if t.dtype == _BOOL and n and max(t.data) > 1:
        raise InvalidArgument("bool tensor has bytes other than 0 and 1")
    return arr


def value_to_pb(x: Any) -> tensor_pb2.Value:
    """Encodes an observation, action or info entry.

    NumPy arrays and scalars become tensors; Python bool/int/float become 0-d bool/int64/float64
    tensors marked ``python_scalar``; ``None`` becomes the wire's none; str becomes text;
    mappings become dicts; tuples become tuples and lists lists. Anything else travels as its
    ``repr`` text. :func:`value_from_pb` gives each back as the type it went as.
    """
    out = tensor_pb2.Value()
    fill_value(out, x)
    return out


def fill_value(out: tensor_pb2.Value, x: Any) -> None:
    """:func:`value_to_pb` into an existing message (nested messages are filled in place:
    protobuf copies a submessage passed to a constructor, which costs more than the encoding)."""
    # Python and NumPy scalars (most info entries) are packed directly: no array round trip.
    if type(x) is float:
        t = out.tensor
        t.dtype, t.data, t.python_scalar = _F64, struct.pack("<d", x), True
    elif isinstance(x, np.float64):
        t = out.tensor
        t.dtype, t.data = _F64, struct.pack("<d", x)
    elif isinstance(x, np.ndarray):
        t = out.tensor
        arr = x if x.dtype.byteorder != ">" else x.astype(x.dtype.newbyteorder("<"))
        t.dtype = dtype_to_pb(arr.dtype)
        t.shape.extend(arr.shape)
        t.data = arr.tobytes()  # C order whatever the layout
    elif isinstance(x, np.generic):
        t = out.tensor
        t.dtype, t.data = dtype_to_pb(x.dtype), x.tobytes()
    elif isinstance(x, bool):
        t = out.tensor
        t.dtype, t.data, t.python_scalar = _BOOL, b"\x01" if x else b"\x00", True
    elif isinstance(x, int):
        t = out.tensor
        if -(1 << 63) <= x < (1 << 63):
            t.dtype, t.data = _I64, struct.pack("<q", x)
        elif 0 <= x < (1 << 64):
            t.dtype, t.data = tensor_pb2.DTYPE_UINT64, struct.pack("<Q", x)
        else:
            raise InvalidArgument(f"the integer {x} does not fit in 64 bits")
        t.python_scalar = True
    elif isinstance(x, float):
        t = out.tensor
        t.dtype, t.data, t.python_scalar = _F64, struct.pack("<d", x), True
    elif x is None:
        out.none.SetInParent()
    elif isinstance(x, str):
        out.text = x
    elif isinstance(x, Mapping):
        fill_dict(out.dict, x)
    elif isinstance(x, (list, tuple)):
        items = out.tuple.items
        for v in x:
            fill_value(items.add(), v)
        out.tuple.SetInParent()
        if isinstance(x, list):
            out.tuple.list = True
    else:
        out.text = repr(x)


def dict_to_pb(d: Mapping[str, Any]) -> tensor_pb2.Dict:
    """Encodes a mapping with string keys, in order (``None`` values too)."""
    out = tensor_pb2.Dict()
    fill_dict(out, d)
    return out


def fill_dict(out: tensor_pb2.Dict, d: Mapping[str, Any]) -> None:
    """:func:`dict_to_pb` into an existing message."""
    items = out.items
    for k, v in d.items():
        item = items.add()
        item.key = str(k)
        fill_value(item.value, v)
    if not d:
        out.SetInParent()


def value_from_pb(v: tensor_pb2.Value) -> Any:
    """Decodes a value without a space, as the type it went as: Python scalars as Python
    ``bool``/``int``/``float``, other 0-d tensors as NumPy scalars, lists as lists, tuples as
    tuples, none as ``None``.

    Raises:
        InvalidArgument: the value is empty or malformed.
    """
    kind = v.WhichOneof("kind")
    if kind == "tensor":
        arr = tensor_from_pb(v.tensor)
        if v.tensor.python_scalar:
            return _python_scalar(arr)
        return arr[()] if arr.ndim == 0 else arr
    if kind == "dict":
        return dict_from_pb(v.dict)
    if kind == "tuple":
        items = [value_from_pb(i) for i in v.tuple.items]
        return items if v.tuple.list else tuple(items)
    if kind == "text":
        return v.text
    if kind == "none":
        return None
    raise InvalidArgument("value is empty; expected a tensor, dict, tuple, text or none")


def _python_scalar(arr: np.ndarray) -> bool | int | float:
    if arr.ndim != 0 or arr.dtype.kind not in "biuf":
        raise InvalidArgument(
            f"a python_scalar tensor must be a 0-d number, got dtype {arr.dtype} and shape {arr.shape}"
        )
    return arr.item()


def dict_from_pb(d: tensor_pb2.Dict) -> dict[str, Any]:
    """Decodes a wire dict.

    Raises:
        InvalidArgument: a key appears twice or a value is malformed.
    """
    out: dict[str, Any] = {}
    for item in d.items:
        if item.key in out:
            raise InvalidArgument(f"dict key {item.key!r} appears twice")
        out[item.key] = value_from_pb(item.value)
    return out


def from_wire(space: spaces.Space, v: tensor_pb2.Value) -> Any:
    """Decodes a value of ``space`` into what a Gymnasium env of that space returns.

    Box, MultiDiscrete and MultiBinary values are arrays (0-d too); Discrete values are NumPy
    integer scalars; Dict values are dicts in the space's key order; Tuple values are tuples.
    The dtype is whatever came over the wire; :func:`check_exact` says whether it is right.
    """
    kind = v.WhichOneof("kind")
    if isinstance(space, spaces.Dict) and kind == "dict":
        # Keys the space lacks still decode, so validation can name them.
        items = dict_from_pb_raw(v.dict)
        return {k: from_wire(space.spaces[k], x) if k in space.spaces else value_from_pb(x) for k, x in items.items()}
    if isinstance(space, spaces.Tuple) and kind == "tuple":
        vals = list(v.tuple.items)
        if len(vals) == len(space.spaces):
            return tuple(from_wire(s, x) for s, x in zip(space.spaces, vals, strict=True))
        return tuple(value_from_pb(x) for x in vals)
    if kind == "tensor":
        arr = tensor_from_pb(v.tensor)
        if v.tensor.python_scalar:
            # A Python env's Discrete observation as a Python int (FrozenLake's).
            return _python_scalar(arr)
        if isinstance(space, spaces.Discrete) and arr.ndim == 0:
            return arr[()]
        return arr
    return value_from_pb(v)


def dict_from_pb_raw(d: tensor_pb2.Dict) -> dict[str, tensor_pb2.Value]:
    """The undecoded values of a wire dict by key.

    Raises:
        InvalidArgument: a key appears twice.
    """
    out: dict[str, tensor_pb2.Value] = {}
    for item in d.items:
        if item.key in out:
            raise InvalidArgument(f"dict key {item.key!r} appears twice")
        out[item.key] = item.value
    return out


# ---------------------------------------------------------------------------------------------
# Spaces


def space_from_pb(s: space_pb2.Space) -> spaces.Space:
    """Decodes a space into the Gymnasium space it describes.

    Raises:
        InvalidArgument: the message is empty or inconsistent.
    """
    kind = s.WhichOneof("kind")
    if kind == "box":
        low, high = tensor_from_pb(s.box.low), tensor_from_pb(s.box.high)
        dt = dtype_from_pb(s.box.dtype)
        if low.dtype != dt or high.dtype != dt or low.shape != tuple(s.box.shape) or high.shape != low.shape:
            raise InvalidArgument("Box low/high must have the Box's dtype and shape")
        return spaces.Box(low=low, high=high, shape=tuple(s.box.shape), dtype=dt)
    if kind == "discrete":
        dt = dtype_from_pb(s.discrete.dtype) if s.discrete.dtype else np.dtype(np.int64)
        return spaces.Discrete(s.discrete.n, start=s.discrete.start, dtype=dt)
    if kind == "multi_discrete":
        nvec = tensor_from_pb(s.multi_discrete.nvec)
        start = tensor_from_pb(s.multi_discrete.start) if s.multi_discrete.HasField("start") else None
        return spaces.MultiDiscrete(nvec, dtype=nvec.dtype, start=start)
    if kind == "multi_binary":
        shape = tuple(int(d) for d in s.multi_binary.shape)
        return spaces.MultiBinary(shape[0] if len(shape) == 1 else list(shape))
    if kind == "dict":
        return spaces.Dict([(i.key, space_from_pb(i.space)) for i in s.dict.items])
    if kind == "tuple":
        return spaces.Tuple([space_from_pb(x) for x in s.tuple.spaces])
    if kind == "text":
        return spaces.Text(s.text.max_length, min_length=s.text.min_length, charset=s.text.charset)
    raise InvalidArgument("space is empty")


# ---------------------------------------------------------------------------------------------
# Actions


def to_action(space: spaces.Space, x: Any, where: str = "") -> Any:
    """A user's action as the exact wire form of ``space``, accepted as a local env of that
    space accepts it: array-likes of the right shape for Box (``numpy.asarray(x, dtype)``, so a
    float64 list into a float32 Box is fine), integers for Discrete, integer array-likes for
    MultiDiscrete, 0/1 array-likes for MultiBinary, a mapping with exactly the space's keys for
    Dict, a sequence of the right length for Tuple, a ``str`` for Text.

    Raises:
        InvalidArgument: anything else (a float for a Discrete, an extra or missing Dict key, a
            tuple for a Dict), naming the space; bounds and values are the server's to check.
    """

    def refuse(what: str) -> InvalidArgument:
        return InvalidArgument(f"invalid action{where}: {what}; the action space is {space}")

    if isinstance(space, (spaces.Box, spaces.MultiDiscrete, spaces.MultiBinary, spaces.Discrete)):
        try:
            raw = np.asarray(x)
        except (ValueError, TypeError) as e:
            raise refuse(f"{x!r} is not an array of numbers ({e})") from None
        if raw.dtype.kind not in "biuf":
            raise refuse(f"{x!r} is not an array of numbers (dtype {raw.dtype})")
        want = tuple(space.shape) if not isinstance(space, spaces.Discrete) else ()
        if raw.shape != want:
            raise refuse(f"shape {raw.shape}, expected {want}")
        integral = isinstance(space, (spaces.Discrete, spaces.MultiDiscrete)) or (
            isinstance(space, spaces.Box) and np.issubdtype(space.dtype, np.integer)
        )
        if integral and raw.dtype.kind == "f":
            # A local Discrete or MultiDiscrete env refuses 1.7 (and 1.0): it is not an integer.
            raise refuse(f"{x!r} is not an integer")
        if isinstance(space, spaces.MultiBinary) and raw.size and not np.isin(raw, (0, 1)).all():
            raise refuse(f"{x!r} holds values other than 0 and 1")
        return np.asarray(raw, dtype=space.dtype)
    if isinstance(space, spaces.Dict):
        if not isinstance(x, Mapping):
            raise refuse(f"got a {type(x).__name__}, expected a dict with keys {list(space.spaces)}")
        extra = [k for k in x if k not in space.spaces]
        missing = [k for k in space.spaces if k not in x]
        if extra or missing:
            parts = [f"unexpected key(s) {extra}"] if extra else []
            parts += [f"missing key(s) {missing}"] if missing else []
            raise refuse(", ".join(parts))
        return {k: to_action(s, x[k], f"{where}[{k!r}]") for k, s in space.spaces.items()}
    if isinstance(space, spaces.Tuple):
        if not isinstance(x, (tuple, list)) or len(x) != len(space.spaces):
            got = f"a {type(x).__name__} of {len(x)}" if isinstance(x, (tuple, list)) else f"a {type(x).__name__}"
            raise refuse(f"got {got}, expected a tuple of {len(space.spaces)}")
        return tuple(to_action(s, v, f"{where}[{i}]") for i, (s, v) in enumerate(zip(space.spaces, x, strict=True)))
    if isinstance(space, spaces.Text):
        if not isinstance(x, str):
            raise refuse(f"got a {type(x).__name__}, expected a str")
        return x
    return x
