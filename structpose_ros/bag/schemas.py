"""ROS 2 Jazzy message types from rosbags' typestore: definitions, type hashes, CDR encoding.

The bag writer needs, per topic type, the ``ros2msg`` schema text (the root definition
followed by one ``MSG: pkg/Type`` block per dependency, separated by 80 ``=``, as rosbag2
writes it), the RIHS01 type hash, and a CDR encoder. All three come from rosbags' Jazzy
typestore (:data:`TYPESTORE`), so no message definition is copied here and no ROS
installation is needed. The schema texts carry no comments; decoders (mcap-ros2-support,
rosbags, rosbag2) read them like rosbag2's own.

:func:`encode` takes any object with the message's field names (the dataclasses of
:mod:`structpose_ros.msgs.types`, rclpy messages, decoded messages): primitive arrays may be
bytes, lists or numpy arrays; a dict may leave fields out (they take ROS's defaults).
"""

from __future__ import annotations

from functools import cache
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.base import Nodetype

#: The message types of ROS 2 Jazzy (rosbags' copy of the Jazzy interface packages).
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)

_DTYPES = {"bool": np.bool_, "byte": np.uint8, "char": np.uint8, "int8": np.int8,
           "uint8": np.uint8, "int16": np.int16, "uint16": np.uint16, "int32": np.int32,
           "uint32": np.uint32, "int64": np.int64, "uint64": np.uint64,
           "float32": np.float32, "float64": np.float64}


def canonical_type(name: str) -> str:
    """``pkg/msg/Type`` for ``pkg/Type`` or ``pkg/msg/Type``; raises ValueError otherwise."""
    parts = name.split("/")
    if len(parts) == 2 or (len(parts) == 3 and parts[1] == "msg"):
        return f"{parts[0]}/msg/{parts[-1]}"
    raise ValueError(f"message type {name!r} is not of the form pkg/msg/Type")


def _known(type_name: str) -> str:
    name = canonical_type(type_name)
    if name not in TYPESTORE.fielddefs:
        raise ValueError(f"message type {name} is not a ROS 2 Jazzy message type known to "
                         "rosbags' typestore")
    return name


@cache
def schema_text(type_name: str) -> str:
    """The ``ros2msg`` schema text of ``type_name`` with its dependencies (module docstring)."""
    return str(TYPESTORE.generate_msgdef(_known(type_name), ros_version=2)[0])


@cache
def type_hash(type_name: str) -> str:
    """RIHS01 type hash of ``type_name`` (what rosbag2 stores as ``topic_type_hash``)."""
    return str(TYPESTORE.hash_rihs01(_known(type_name)))


def _default(node: int, args: Any) -> Any:
    """The value of a field a message leaves out, as ROS initialises it."""
    if node == Nodetype.BASE:
        return "" if args[0] == "string" else 0
    if node == Nodetype.NAME:
        return {}
    (sub_node, sub_args), count = args
    if node == Nodetype.ARRAY and sub_node == Nodetype.BASE:
        return [""] * count if sub_args[0] == "string" else [0] * count
    return [{}] * count if node == Nodetype.ARRAY else []


def _field(value: Any, node: int, args: Any) -> Any:
    if node == Nodetype.BASE:
        base = args[0]
        if base == "string":
            return str(value)
        if base == "bool":
            return bool(value)
        return float(value) if base.startswith("float") else int(value)
    if node == Nodetype.NAME:
        return _message(value, args)
    (sub_node, sub_args), _ = args
    if sub_node != Nodetype.BASE:
        return [_message(v, sub_args) for v in value]
    base = sub_args[0]
    if base == "string":
        return [str(v) for v in value]
    dtype = np.dtype(_DTYPES[base])
    if isinstance(value, (bytes, bytearray, memoryview)) and dtype.itemsize == 1:
        return np.frombuffer(value, dtype=dtype)
    return np.asarray(value, dtype=dtype).reshape(-1)


def _message(value: Any, type_name: str) -> Any:
    """The rosbags message of ``type_name`` holding the fields of ``value``."""
    _, fields = TYPESTORE.fielddefs[type_name]
    kwargs = {}
    for name, (node, args) in fields:
        if name == "structure_needs_at_least_one_member":
            kwargs[name] = 0
            continue
        if isinstance(value, dict):
            field = value.get(name, _default(node, args))
        else:
            try:
                field = getattr(value, name)
            except AttributeError:
                raise ValueError(f"{type_name} has no field {name!r} in "
                                 f"{type(value).__name__}") from None
        kwargs[name] = _field(field, node, args)
    return TYPESTORE.types[type_name](**kwargs)


def encode(msg: Any, type_name: str) -> bytes:
    """CDR bytes (little endian, with the 4-byte encapsulation header) of ``msg``.

    Raises ValueError for an unknown type or a missing field, TypeError / OverflowError for
    a value that does not fit its field.
    """
    name = _known(type_name)
    return bytes(TYPESTORE.serialize_cdr(_message(msg, name), name))


def decode(data: bytes | memoryview, type_name: str) -> Any:
    """The message (a rosbags dataclass; primitive arrays as numpy) of CDR bytes."""
    return TYPESTORE.deserialize_cdr(data, _known(type_name))
