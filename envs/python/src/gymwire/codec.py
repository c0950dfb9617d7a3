"""Conversions between NumPy/Gymnasium objects and the gymwire v1 wire messages.

Tensors travel as raw little-endian bytes plus dtype and shape, so decoding is one
``numpy.frombuffer`` per tensor, never a per-element loop. Dtypes are kept exactly: a float32
array is sent as float32 and comes back as float32.

Decoding is space-aware where a space is known (an observation of a Box is always an
``ndarray``, of a Discrete a NumPy integer scalar) and generic otherwise (``info``: 0-d tensors
become NumPy scalars).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping, Sequence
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
    tensors; str becomes text; mappings become dicts (``None`` entries are dropped: the schema
    has no null); lists and tuples become tuples. Anything else travels as its ``repr`` text.
    """
    out = tensor_pb2.Value()
    fill_value(out, x)
    return out


def fill_value(out: tensor_pb2.Value, x: Any) -> None:
    """:func:`value_to_pb` into an existing message (nested messages are filled in place:
    protobuf copies a submessage passed to a constructor, which costs more than the encoding)."""
    # Python and NumPy scalars (most info entries) are packed directly: no array round trip.
    if isinstance(x, (float, np.float64)):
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
        t.dtype, t.data = _BOOL, b"\x01" if x else b"\x00"
    elif isinstance(x, int):
        t = out.tensor
        t.dtype, t.data = _I64, struct.pack("<q", x)
    elif isinstance(x, str):
        out.text = x
    elif isinstance(x, Mapping):
        fill_dict(out.dict, x)
    elif isinstance(x, (list, tuple)):
        items = out.tuple.items
        for v in x:
            fill_value(items.add(), v)
        if not x:
            out.tuple.SetInParent()
    else:
        out.text = repr(x)


def dict_to_pb(d: Mapping[str, Any]) -> tensor_pb2.Dict:
    """Encodes a mapping with string keys, in order, dropping ``None`` values."""
    out = tensor_pb2.Dict()
    fill_dict(out, d)
    return out


def fill_dict(out: tensor_pb2.Dict, d: Mapping[str, Any]) -> None:
    """:func:`dict_to_pb` into an existing message."""
    items = out.items
    for k, v in d.items():
        if v is not None:
            item = items.add()
            item.key = str(k)
            fill_value(item.value, v)
    if not d:
        out.SetInParent()


def value_from_pb(v: tensor_pb2.Value) -> Any:
    """Decodes a value without a space: 0-d tensors become NumPy scalars.

    Raises:
        InvalidArgument: the value is empty or malformed.
    """
    kind = v.WhichOneof("kind")
    if kind == "tensor":
        arr = tensor_from_pb(v.tensor)
        return arr[()] if arr.ndim == 0 else arr
    if kind == "dict":
        return dict_from_pb(v.dict)
    if kind == "tuple":
        return tuple(value_from_pb(i) for i in v.tuple.items)
    if kind == "text":
        return v.text
    raise InvalidArgument("value is empty; expected a tensor, dict, tuple or text")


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
            return tuple(from_wire(s, x) for s, x in zip(space.spaces, vals))
        return tuple(value_from_pb(x) for x in vals)
    if kind == "tensor":
        arr = tensor_from_pb(v.tensor)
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


def space_to_pb(space: spaces.Space) -> space_pb2.Space:
    """Encodes a Gymnasium space.

    Raises:
        InvalidArgument: a space kind the protocol does not carry (Graph, Sequence, OneOf).
    """
    if isinstance(space, spaces.Box):
        return space_pb2.Space(
            box=space_pb2.BoxSpace(
                dtype=dtype_to_pb(space.dtype),
                shape=space.shape,
                low=tensor_to_pb(np.asarray(space.low, dtype=space.dtype)),
                high=tensor_to_pb(np.asarray(space.high, dtype=space.dtype)),
            )
        )
    if isinstance(space, spaces.Discrete):
        return space_pb2.Space(
            discrete=space_pb2.DiscreteSpace(n=int(space.n), start=int(space.start), dtype=dtype_to_pb(space.dtype))
        )
    if isinstance(space, spaces.MultiDiscrete):
        return space_pb2.Space(
            multi_discrete=space_pb2.MultiDiscreteSpace(
                nvec=tensor_to_pb(np.asarray(space.nvec, dtype=space.dtype)),
                start=tensor_to_pb(np.asarray(space.start, dtype=space.dtype)),
            )
        )
    if isinstance(space, spaces.MultiBinary):
        return space_pb2.Space(multi_binary=space_pb2.MultiBinarySpace(shape=space.shape))
    if isinstance(space, spaces.Dict):
        return space_pb2.Space(
            dict=space_pb2.DictSpace(
                items=[space_pb2.DictSpaceItem(key=k, space=space_to_pb(s)) for k, s in space.spaces.items()]
            )
        )
    if isinstance(space, spaces.Tuple):
        return space_pb2.Space(tuple=space_pb2.TupleSpace(spaces=[space_to_pb(s) for s in space.spaces]))
    if isinstance(space, spaces.Text):
        return space_pb2.Space(
            text=space_pb2.TextSpace(
                min_length=space.min_length, max_length=space.max_length, charset="".join(space.character_list)
            )
        )
    raise InvalidArgument(
        f"{space} cannot travel on the wire; expected Box, Discrete, MultiDiscrete, MultiBinary, Dict, Tuple or Text"
    )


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
# Validation


class OutOfBounds(InvalidArgument):
    """An action of the right kind, dtype and shape with an element outside the Box bounds."""


def check_exact(space: spaces.Space, x: Any) -> None:
    """Checks that ``x`` (decoded from the wire) is in ``space`` with its dtype exactly.

    Raises:
        OutOfBounds: only the Box bounds are violated (clippable).
        InvalidArgument: anything else, with what was wrong and what the space expects.
    """
    if isinstance(space, spaces.Box):
        _check_array(x, space.dtype, space.shape)
        # One comparison answers the common case: NaN fails it, and so does ±Inf unless the
        # bound is infinite, which only a finite-bounds Box can rule out.
        if (x >= space.low).all() and (x <= space.high).all() and (_bounded(space) or np.isfinite(x).all()):
            return
        if np.issubdtype(space.dtype, np.floating) and not np.all(np.isfinite(x)):
            i = int(np.flatnonzero(~np.isfinite(x))[0])
            raise InvalidArgument(f"element {i} is {x.reshape(-1)[i]}; expected a finite number")
        below, above = x < space.low, x > space.high
        if below.any() or above.any():
            i = int(np.flatnonzero(below | above)[0])
            v = x.reshape(-1)[i]
            side = f"below low = {space.low.reshape(-1)[i]}" if below.reshape(-1)[i] else f"above high = {space.high.reshape(-1)[i]}"
            raise OutOfBounds(f"element {i} = {v} is {side}")
        return
    if isinstance(space, spaces.Discrete):
        _check_array(np.asarray(x), space.dtype, ())
        v = int(x)
        if not space.start <= v < space.start + space.n:
            raise InvalidArgument(f"{v} is not in {{{space.start}, ..., {space.start + space.n - 1}}}")
        return
    if isinstance(space, spaces.MultiDiscrete):
        _check_array(x, space.dtype, space.shape)
        bad = (x < space.start) | (x >= space.start + space.nvec)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise InvalidArgument(f"element {i} = {x.reshape(-1)[i]} is out of range")
        return
    if isinstance(space, spaces.MultiBinary):
        _check_array(x, space.dtype, space.shape)
        if not np.isin(x, (0, 1)).all():
            raise InvalidArgument("MultiBinary values must be 0 or 1")
        return
    if isinstance(space, spaces.Dict):
        if not isinstance(x, dict) or set(x) != set(space.spaces):
            got = sorted(x) if isinstance(x, dict) else type(x).__name__
            raise InvalidArgument(f"Dict keys {got} do not match the space's keys {list(space.spaces)}")
        for k, s in space.spaces.items():
            try:
                check_exact(s, x[k])
            except InvalidArgument as e:
                raise type(e)(f"[{k!r}]: {e}") from None
        return
    if isinstance(space, spaces.Tuple):
        if not isinstance(x, tuple) or len(x) != len(space.spaces):
            raise InvalidArgument(f"expected a Tuple of {len(space.spaces)} values, got {type(x).__name__}")
        for i, (s, v) in enumerate(zip(space.spaces, x)):
            try:
                check_exact(s, v)
            except InvalidArgument as e:
                raise type(e)(f"[{i}]: {e}") from None
        return
    if isinstance(space, spaces.Text):
        if not isinstance(x, str) or not space.contains(x):
            raise InvalidArgument(f"{x!r} is not in {space}")
        return
    raise InvalidArgument(f"{space} is not supported on the wire")


_BOUNDED: dict[int, tuple[spaces.Box, bool]] = {}


def _bounded(space: spaces.Box) -> bool:
    # Box.is_bounded() costs more than the whole check; a space's bounds never change. The
    # space is kept in the entry so its id cannot be reused while cached.
    hit = _BOUNDED.get(id(space))
    if hit is None or hit[0] is not space:
        hit = _BOUNDED[id(space)] = (space, bool(space.is_bounded()))
    return hit[1]


def _check_array(x: Any, dtype: np.dtype, shape: Sequence[int]) -> None:
    if not isinstance(x, (np.ndarray, np.generic)):
        raise InvalidArgument(f"got a {type(x).__name__}, expected a {np.dtype(dtype)} tensor of shape {tuple(shape)}")
    if x.dtype != dtype:
        raise InvalidArgument(f"dtype is {x.dtype}, expected {np.dtype(dtype)}")
    if tuple(np.shape(x)) != tuple(shape):
        raise InvalidArgument(f"shape is {np.shape(x)}, expected {tuple(shape)}")


def clip(space: spaces.Space, x: Any) -> Any:
    """Clips every Box (also nested) of ``x`` into its bounds, keeping dtypes."""
    if isinstance(space, spaces.Box):
        return np.clip(x, space.low, space.high).astype(space.dtype, copy=False)
    if isinstance(space, spaces.Dict):
        return {k: clip(s, x[k]) for k, s in space.spaces.items()}
    if isinstance(space, spaces.Tuple):
        return tuple(clip(s, v) for s, v in zip(space.spaces, x))
    return x


def to_space_dtype(space: spaces.Space, x: Any) -> Any:
    """Converts a user's action to the exact wire form of ``space`` (what ``numpy.asarray(x,
    dtype)`` does for Box), so a client never sends a float64 action to a float32 Box."""
    if isinstance(space, (spaces.Box, spaces.MultiDiscrete, spaces.MultiBinary)):
        return np.asarray(x, dtype=space.dtype)
    if isinstance(space, spaces.Discrete):
        return np.asarray(x, dtype=space.dtype).reshape(())
    if isinstance(space, spaces.Dict):
        return {k: to_space_dtype(s, x[k]) for k, s in space.spaces.items()}
    if isinstance(space, spaces.Tuple):
        return tuple(to_space_dtype(s, v) for s, v in zip(space.spaces, x))
    return x
