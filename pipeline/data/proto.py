"""Protobuf messages of `episodes.mcap`, built at import time from a descriptor written here.

No protoc is needed: the FileDescriptorProto below is the whole schema, and its serialised
FileDescriptorSet travels inside every MCAP file, so Rerun and Foxglove decode the messages by
reflection.

  bridger.Observation  /observation  episode_index, frame_index, values (obs_dim floats)
  bridger.Action       /action       episode_index, frame_index, values (action_dim floats)
  bridger.StepResult   /step         episode_index, frame_index, reward, terminated, truncated, success
  bridger.EpisodeStart /episode      episode_index, num_steps, seed (uint64: 0 .. 2**64 - 1,
                                     as Minari's 64-bit auto-seeds need), has_seed
  bridger.InitialState /episode/initial_state   episode_index, keys, sizes, values: the
                       state the episode started from, key i's sizes[i] values in order

Where a dataset names its dimensions, `named_vector` builds one more message per vector
(bridger.named.Observation, bridger.named.Action) whose fields are those names (float), so
a viewer that knows only the schema (Foxglove's plots and raw messages) shows `latch`, not
`values[27]`; its schema is the dataset's own and travels in the file the same way.
"""
from __future__ import annotations

import keyword
import re

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

PACKAGE = "bridger"
FILE_NAME = "bridger/episodes.proto"

_F = descriptor_pb2.FieldDescriptorProto
_TYPES = {"uint32": _F.TYPE_UINT32, "uint64": _F.TYPE_UINT64, "float": _F.TYPE_FLOAT,
          "double": _F.TYPE_DOUBLE, "bool": _F.TYPE_BOOL, "int64": _F.TYPE_INT64,
          "string": _F.TYPE_STRING}

# message name -> [(field name, type, repeated)], field numbers in order from 1.
MESSAGES: dict[str, list[tuple[str, str, bool]]] = {
    "Observation": [("episode_index", "uint32", False), ("frame_index", "uint32", False),
                    ("values", "float", True)],
    "Action": [("episode_index", "uint32", False), ("frame_index", "uint32", False),
               ("values", "float", True)],
    "StepResult": [("episode_index", "uint32", False), ("frame_index", "uint32", False),
                   ("reward", "double", False), ("terminated", "bool", False),
                   ("truncated", "bool", False), ("success", "bool", False)],
    "EpisodeStart": [("episode_index", "uint32", False), ("num_steps", "uint32", False),
                     ("seed", "uint64", False), ("has_seed", "bool", False)],
    "InitialState": [("episode_index", "uint32", False), ("keys", "string", True),
                     ("sizes", "uint32", True), ("values", "double", True)],
}


def _file_proto() -> descriptor_pb2.FileDescriptorProto:
    fp = descriptor_pb2.FileDescriptorProto(name=FILE_NAME, package=PACKAGE, syntax="proto3")
    for name, spec in MESSAGES.items():
        msg = fp.message_type.add(name=name)
        for number, (fname, ftype, repeated) in enumerate(spec, start=1):
            msg.field.add(name=fname, number=number, type=_TYPES[ftype],
                          label=_F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL)
    return fp


FILE_PROTO = _file_proto()
_POOL = descriptor_pool.DescriptorPool()
_POOL.Add(FILE_PROTO)


def _message_class(name: str):
    return message_factory.GetMessageClass(_POOL.FindMessageTypeByName(f"{PACKAGE}.{name}"))


Observation = _message_class("Observation")
Action = _message_class("Action")
StepResult = _message_class("StepResult")
EpisodeStart = _message_class("EpisodeStart")
InitialState = _message_class("InitialState")


def file_descriptor_set() -> bytes:
    """The serialised FileDescriptorSet that an MCAP protobuf schema record carries."""
    return descriptor_pb2.FileDescriptorSet(file=[FILE_PROTO]).SerializeToString()


NAMED_PACKAGE = f"{PACKAGE}.named"


def field_names(names: list[str]) -> list[str]:
    """Protobuf field names for dimension names: every character outside [A-Za-z0-9_] an
    underscore, a leading digit (or an empty name) prefixed with `d`, repeats suffixed _2, _3,
    ...; the proto3 JSON names (camelCase) distinct too, since a pool refuses clashes."""
    out, seen = [], {"episode_index", "frame_index"}
    json_seen = {_json_name(n) for n in seen}
    for name in names:
        base = re.sub(r"[^A-Za-z0-9_]", "_", str(name)) or "d"
        if base[0].isdigit() or keyword.iskeyword(base):
            base = f"d{base}" if base[0].isdigit() else f"{base}_"
        cand, k = base, 1
        while cand in seen or _json_name(cand) in json_seen:
            k += 1
            cand = f"{base}_{k}"
        seen.add(cand)
        json_seen.add(_json_name(cand))
        out.append(cand)
    return out


def _json_name(name: str) -> str:
    parts = name.split("_")
    return (parts[0] + "".join(p[:1].upper() + p[1:] for p in parts[1:])).lower()


def named_vector(message: str, names: list[str]):
    """(message class, serialised FileDescriptorSet, field names) of `bridger.named.<message>`:
    episode_index, frame_index, then one float field per name, in order (field numbers from 3);
    `message` is "Observation" or "Action". Set field i with `setattr(msg, fields[i], value)`."""
    fields = field_names(names)
    fp = descriptor_pb2.FileDescriptorProto(name=f"bridger/named_{message.lower()}.proto",
                                            package=NAMED_PACKAGE, syntax="proto3")
    msg = fp.message_type.add(name=message)
    for number, (fname, ftype) in enumerate([("episode_index", "uint32"), ("frame_index", "uint32")]
                                            + [(f, "float") for f in fields], start=1):
        msg.field.add(name=fname, number=number, type=_TYPES[ftype], label=_F.LABEL_OPTIONAL)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fp)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{NAMED_PACKAGE}.{message}"))
    return cls, descriptor_pb2.FileDescriptorSet(file=[fp]).SerializeToString(), fields
