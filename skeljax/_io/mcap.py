"""MCAP files: skeljax's own JSON skeleton channels, and Azure Kinect ROS 2 body tracking.

**Written** (`write`): per skeleton channel (`/skeleton`, and `/skeleton/raw` for `raw=` clips)

- a JSON channel with the JSON Schema `skeljax.SkeletonFrame` (`SKELETON_FRAME_SCHEMA`): one
  message per capture time, holding every body present then::

      {"timestamp": {"sec": ..., "nsec": ...}, "frame": 0,
       "bodies": [{"body_id": "0", "positions": [x0, y0, z0, x1, ...], "states": [2, 1, ...],
                   "reliable": [true, ...], "confidence": [...]}]}

  `positions` are metres in skeljax camera coordinates; a missing joint's three values are
  `null` (NaN is not JSON). `reliable`, `confidence` and `swapped` (joints whose observation
  was their left/right mirror partner's: a repaired swap) are present when the clip has them.
  The message log time is the capture time in nanoseconds (`round(t * 1e9)`).
- the topology (`topology_to_string`), fps, body order and bone lengths in the channel
  metadata, and the topology and fps again in a metadata record `skeljax.topology`;
- with `metadata=`, a metadata record `skeljax.provenance` (`PROVENANCE_RECORD`) holding those
  strings: a refined output (`skeljax refine`, `skeljax batch`) carries its provenance there,
  the same texts as the NPZ keys of those names (`skeljax._provenance`): `config` (the
  `RefineConfig` as JSON, the form `--config` reads), `skeljax_version`, and `solver` (JSON
  list, per body in the order of the channel's `bodies`: steps, converged, term values, swaps
  repaired). `read_mcap_metadata` reads it back;
- with `scene=True`, a `<channel>/scene` channel of `foxglove.SceneUpdate` JSON messages (frame
  `camera`): per body, one sphere per finite joint coloured by state (tracked green, inferred
  yellow, not tracked red; a joint whose swap was repaired magenta, `SWAPPED_COLOR`) and one `LINE_LIST` primitive with the bones whose two joints are
  finite. Each update first deletes all earlier entities of its topic, so a body that leaves
  the view disappears.

**Read** (`read_mcap`, and `FORMAT.read` which picks the channel itself):

- skeljax's channels (one `Clip` per `body_id`, timestamps from the log times);
- the Azure Kinect ROS driver's body tracking topic (`visualization_msgs/msg/MarkerArray`, on
  `/body_tracking_data`): marker id = body id * 100 + k4abt joint index, positions in metres in
  the depth camera frame (x right, y down, z forward). They are rotated 180 degrees about z,
  `(x, y, z) -> (-x, -y, z)`, into the Kinect v2 camera space that skeljax uses (x to the
  sensor's left, y up, z forward; Microsoft's `CameraSpacePoint` documentation). Needs
  `mcap-ros2-support` (`pip install skeljax[ros2]`).

Files are read in one pass with CRC checks (`StreamReader(validate_crcs=True)`). A file that
ends early (a recording cut off) or has a damaged chunk yields every message before the damage
and a `warnings.warn` that names the file and the byte where reading stopped.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import os
import struct
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from .._clip import INFERRED, NOT_TRACKED, TRACKED, Clip
from .._errors import FormatError, InputError
from .._topology import AZURE_KINECT, PRESETS, Topology, get_topology, topology_to_string
from ._registry import Format

MAGIC = b"\x89MCAP0\r\n"
SCHEMA_NAME = "skeljax.SkeletonFrame"
SCENE_SCHEMA_NAME = "foxglove.SceneUpdate"
TOPOLOGY_RECORD = "skeljax.topology"
PROVENANCE_RECORD = "skeljax.provenance"
DEFAULT_CHANNEL = "/skeleton"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
FRAME_ID = "camera"

# Azure Kinect depth camera (x right, y down, z forward) -> Kinect v2 camera space
# (x to the sensor's left, y up, z forward): a rotation of 180 degrees about z.
AZURE_TO_SKELJAX = np.array([-1.0, -1.0, 1.0])

JOINT_DIAMETER = 0.04  # m, scene spheres
BONE_THICKNESS = 0.01  # m, scene lines
STATE_COLORS = {
    TRACKED: {"r": 0.1, "g": 0.8, "b": 0.1, "a": 1.0},
    INFERRED: {"r": 1.0, "g": 0.85, "b": 0.0, "a": 1.0},
    NOT_TRACKED: {"r": 0.9, "g": 0.1, "b": 0.1, "a": 1.0},
}
SWAPPED_COLOR = {"r": 1.0, "g": 0.0, "b": 1.0, "a": 1.0}  # magenta: a repaired left/right swap
BONE_COLORS = {False: {"r": 0.2, "g": 0.6, "b": 1.0, "a": 1.0}, True: {"r": 0.6, "g": 0.6, "b": 0.6, "a": 0.8}}

# What a damaged or cut-off file raises inside the mcap reader (set by `_load_mcap`).
_DAMAGE: tuple[type[BaseException], ...] = ()


def _load_mcap() -> None:
    """Import the `mcap` package (and `zstandard`) on first use, into this module's globals:
    ≈ 55 ms of start-up that a command which never reads or writes MCAP does not pay."""
    global McapError, UnsupportedCompressionError, Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema
    global CRCValidationError, StreamReader, breakup_chunk, MessageEncoding, SchemaEncoding, CompressionType
    global Writer, _DAMAGE, _COMPRESSION
    if _DAMAGE:
        return
    from mcap.exceptions import McapError, UnsupportedCompressionError
    from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema
    from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
    from mcap.well_known import MessageEncoding, SchemaEncoding
    from mcap.writer import CompressionType, Writer

    damage: tuple[type[BaseException], ...] = (McapError, ValueError, struct.error, EOFError, RuntimeError)
    if importlib.util.find_spec("zstandard") is not None:
        import zstandard

        damage = (*damage, zstandard.ZstdError)
        _COMPRESSION = CompressionType.ZSTD
    else:  # mcap lists zstandard as a dependency; this only guards a broken install
        _COMPRESSION = CompressionType.NONE
    _DAMAGE = damage


# ---------------------------------------------------------------------------------------
# JSON Schemas
# ---------------------------------------------------------------------------------------

def _time_schema(description: str) -> dict:
    return {
        "type": "object",
        "title": "time",
        "description": description,
        "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
        },
    }


# Foxglove builds its message datatypes from "type"/"properties"/"items" and rejects a list
# of types (["number", "null"]), so coordinates are typed "number" and the null that marks a
# missing joint is stated in the description.
SKELETON_FRAME_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": SCHEMA_NAME,
    "description": "The skeletons of all bodies seen at one capture time (skeljax).",
    "type": "object",
    "properties": {
        "timestamp": _time_schema("Capture time; equal to the message's log time."),
        "frame": {"type": "integer", "minimum": 0, "description": "Index of this capture time in the channel."},
        "bodies": {
            "type": "array",
            "description": "The bodies present at this time.",
            "items": {
                "type": "object",
                "properties": {
                    "body_id": {"type": "string", "description": "Identifier of the body track."},
                    "positions": {
                        "type": "array",
                        "items": {"type": "number"},
                        "description": "x, y, z of each joint in topology order, flattened; metres, "
                        "camera coordinates (x to the sensor's left, y up, z forward). A missing "
                        "joint's three values are null.",
                    },
                    "states": {
                        "type": "array",
                        "items": {"type": "integer", "minimum": 0, "maximum": 2},
                        "description": "Per joint: 0 not tracked, 1 inferred, 2 tracked.",
                    },
                    "reliable": {
                        "type": "array",
                        "items": {"type": "boolean"},
                        "description": "Optional per-joint trust flags of a refined skeleton.",
                    },
                    "confidence": {
                        "type": "array",
                        "items": {"type": "number"},
                        "description": "Optional raw per-joint confidence of the source (null if unknown).",
                    },
                    "swapped": {
                        "type": "array",
                        "items": {"type": "boolean"},
                        "description": "Optional per-joint flags of a refined skeleton: the observation was "
                        "the left/right mirror partner's (a repaired swap).",
                    },
                },
                "required": ["body_id", "positions", "states"],
            },
        },
    },
    "required": ["timestamp", "frame", "bodies"],
}


def _fox(name: str, description: str, properties: dict) -> dict:
    return {"title": f"foxglove.{name}", "description": description, "type": "object", "properties": properties}


def _numbers(*names: str) -> dict:
    return {n: {"type": "number"} for n in names}


_XYZ = _numbers("x", "y", "z")


def _pose(description: str) -> dict:
    return _fox("Pose", description, {
        "position": _fox("Vector3", "Point denoting position in 3D space", _numbers("x", "y", "z")),
        "orientation": _fox("Quaternion", "Quaternion denoting orientation in 3D space", _numbers("x", "y", "z", "w")),
    })


def _color(description: str) -> dict:
    return _fox("Color", description, _numbers("r", "g", "b", "a"))


# The subset of foxglove/schemas `SceneUpdate.json` that the scene messages use (entities
# with spheres and lines); field names, types and enum values as published there.
SCENE_UPDATE_SCHEMA = {
    "title": SCENE_SCHEMA_NAME,
    "description": "An update to the entities displayed in a 3D scene",
    "type": "object",
    "properties": {
        "deletions": {
            "type": "array",
            "description": "Scene entities to delete",
            "items": _fox("SceneEntityDeletion", "Command to remove previously published entities", {
                "timestamp": _time_schema("Only matching entities earlier than this timestamp will be deleted."),
                "type": {
                    "title": "foxglove.SceneEntityDeletionType",
                    "description": "Type of deletion action to perform",
                    "oneOf": [
                        {"title": "MATCHING_ID", "const": 0, "description": "Delete the entity with `id`"},
                        {"title": "ALL", "const": 1, "description": "Delete all entities on the topic"},
                    ],
                },
                "id": {"type": "string", "description": "Identifier which must match if `type` is `MATCHING_ID`."},
            }),
        },
        "entities": {
            "type": "array",
            "description": "Scene entities to add or replace",
            "items": _fox("SceneEntity", "A visual element in a 3D scene", {
                "timestamp": _time_schema("Timestamp of the entity"),
                "frame_id": {"type": "string", "description": "Frame of reference"},
                "id": {"type": "string", "description": "Identifier for the entity"},
                "lifetime": {
                    "type": "object",
                    "title": "duration",
                    "description": "Zero: the entity remains until replaced or deleted",
                    "properties": {
                        "sec": {"type": "integer"},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
                    },
                },
                "frame_locked": {"type": "boolean", "description": "Whether the entity follows `frame_id`"},
                "metadata": {
                    "type": "array",
                    "description": "Additional user-provided metadata",
                    "items": _fox("KeyValuePair", "A key with its associated value", {
                        "key": {"type": "string"}, "value": {"type": "string"},
                    }),
                },
                "spheres": {
                    "type": "array",
                    "description": "Sphere primitives",
                    "items": _fox("SpherePrimitive", "A primitive representing a sphere or ellipsoid", {
                        "pose": _pose("Position of the center of the sphere and orientation of the sphere"),
                        "size": _fox("Vector3", "Size (diameter) of the sphere along each axis", _XYZ),
                        "color": _color("Color of the sphere"),
                    }),
                },
                "lines": {
                    "type": "array",
                    "description": "Line primitives",
                    "items": _fox("LinePrimitive", "A primitive representing a series of points connected by lines", {
                        "type": {
                            "title": "foxglove.LineType",
                            "description": "Drawing primitive to use for lines",
                            "oneOf": [
                                {"title": "LINE_STRIP", "const": 0, "description": "0-1, 1-2, ..., (n-1)-n"},
                                {"title": "LINE_LOOP", "const": 1, "description": "0-1, 1-2, ..., (n-1)-n, n-0"},
                                {"title": "LINE_LIST", "const": 2, "description": "0-1, 2-3, 4-5, ..."},
                            ],
                        },
                        "pose": _pose("Origin of lines relative to reference frame"),
                        "thickness": {"type": "number", "description": "Line thickness"},
                        "scale_invariant": {"type": "boolean", "description": "Thickness in pixels (true) or metres"},
                        "points": {
                            "type": "array",
                            "description": "Points along the line",
                            "items": _fox("Point3", "A point representing a position in 3D space", _XYZ),
                        },
                        "color": _color("Solid color to use for the whole line"),
                    }),
                },
            }),
        },
    },
}


# ---------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------

def _library() -> str:
    from .. import __version__  # the package's own (an editable install's metadata can be stale)

    return f"skeljax/{__version__}"


def _nullable(values: np.ndarray) -> list:
    """A flat list of floats with `None` where a value is not finite."""
    return [v if math.isfinite(v) else None for v in np.asarray(values, dtype=float).ravel().tolist()]


def _time_json(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


@dataclasses.dataclass
class _Group:
    """One skeleton channel to write: its clips, body ids and capture times in ns."""

    topic: str
    clips: list[Clip]
    ids: list[str]
    times_ns: list[np.ndarray]
    raw: bool

    @property
    def topology(self) -> Topology:
        return self.clips[0].topology

    def metadata(self) -> dict[str, str]:
        if not self.clips:
            return {}
        meta = {
            "topology": topology_to_string(self.topology),
            "fps": repr(self.clips[0].fps),
            "bodies": json.dumps(self.ids),
            "frame_id": FRAME_ID,
        }
        lengths = {i: _nullable(c.bone_lengths) for i, c in zip(self.ids, self.clips) if c.bone_lengths is not None}
        if lengths:
            meta["bone_lengths"] = json.dumps(lengths)
        return meta

    def events(self) -> list[tuple[int, list[tuple[str, Clip, int]]]]:
        """Capture times (ns, increasing) with the (body id, clip, frame) present at each."""
        at: dict[int, list[tuple[str, Clip, int]]] = {}
        for bid, clip, ns in zip(self.ids, self.clips, self.times_ns):
            for i, t in enumerate(ns.tolist()):
                at.setdefault(t, []).append((bid, clip, i))
        return sorted(at.items())


def _group(path: Path, topic: str, clips: Sequence[Clip], raw: bool) -> _Group:
    clips = list(clips)
    what = "raw clips" if raw else "clips"
    for c in clips[1:]:
        if c.topology != clips[0].topology:
            raise InputError(
                f"all {what} of one MCAP channel need one topology: got {clips[0].topology.name!r} "
                f"and {c.topology.name!r}", path=path,
            )
        if c.fps != clips[0].fps:
            raise InputError(f"all {what} of one MCAP channel need one fps: got {clips[0].fps} and {c.fps}", path=path)
    ids = [str(i) if c.body_id is None else str(c.body_id) for i, c in enumerate(clips)]
    if len(set(ids)) != len(ids):
        raise InputError(f"{what} need distinct body ids to share one MCAP channel, got {ids}", path=path)
    times = []
    for bid, c in zip(ids, clips):
        t = np.asarray(c.times, dtype=float)
        bad = np.flatnonzero(~np.isfinite(t) | (t < 0))
        if bad.size:
            raise InputError(
                f"body {bid}: timestamp {t[bad[0]]!r} cannot be an MCAP log time (needs finite seconds >= 0)",
                path=path, frame=int(bad[0]),
            )
        times.append(np.round(t * 1e9).astype(np.int64))
    return _Group(topic, clips, ids, times, raw)


def _body_json(bid: str, clip: Clip, i: int) -> dict:
    body = {"body_id": bid, "positions": _nullable(clip.positions[i]), "states": clip.states[i].tolist()}
    if clip.reliable is not None:
        body["reliable"] = np.asarray(clip.reliable[i], dtype=bool).tolist()
    if clip.confidence is not None:
        body["confidence"] = _nullable(clip.confidence[i])
    if clip.swapped is not None:
        body["swapped"] = np.asarray(clip.swapped[i], dtype=bool).tolist()
    return body


def _dumps(obj: dict) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


_ORIENTATION = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
_IDENTITY_POSE = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": _ORIENTATION}


def _scene_json(ns: int, bodies: list[tuple[str, Clip, int]], raw: bool) -> dict:
    """A `foxglove.SceneUpdate`: delete the topic's earlier entities, then one entity per body."""
    stamp = _time_json(ns)
    size = {"x": JOINT_DIAMETER, "y": JOINT_DIAMETER, "z": JOINT_DIAMETER}
    entities = []
    for bid, clip, i in bodies:
        pos = clip.positions[i]
        ok = np.isfinite(pos).all(axis=-1).tolist()
        points = [{"x": x, "y": y, "z": z} if good else None for (x, y, z), good in zip(pos.tolist(), ok)]
        swapped = [False] * len(points) if clip.swapped is None else np.asarray(clip.swapped[i], bool).tolist()
        spheres = [
            {"pose": {"position": p, "orientation": _ORIENTATION}, "size": size,
             "color": SWAPPED_COLOR if w else STATE_COLORS[s]}
            for p, s, w in zip(points, clip.states[i].tolist(), swapped)
            if p is not None
        ]
        segments = [points[k] for a, b in clip.topology.bones if ok[a] and ok[b] for k in (a, b)]
        lines = {
            "type": 2,  # LINE_LIST
            "pose": _IDENTITY_POSE,
            "thickness": BONE_THICKNESS,
            "scale_invariant": False,
            "points": segments,
            "color": BONE_COLORS[raw],
        }
        entities.append({
            "timestamp": stamp,
            "frame_id": FRAME_ID,
            "id": f"body {bid}",
            "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": False,
            "metadata": [{"key": "body_id", "value": bid}],
            "spheres": spheres,
            "lines": [lines],
        })
    return {"deletions": [{"timestamp": stamp, "type": 1, "id": ""}], "entities": entities}  # type 1: ALL


def write_mcap(
    path: str | os.PathLike,
    clips: Sequence[Clip],
    *,
    raw: Sequence[Clip] | None = None,
    scene: bool = True,
    channel: str = DEFAULT_CHANNEL,
    chunk_size: int = 256 * 1024,
    metadata: dict[str, str] | None = None,
) -> None:
    """Write `clips` (the bodies of one recording) to an MCAP file for Foxglove and `read_mcap`.

    **Arguments:**

    - `path`: the file, written exactly there.
    - `clips`: body tracks sharing one topology and fps, merged by capture time (`clip.times`,
      seconds >= 0) onto the JSON channel `channel`.
    - `raw`: optional unrefined clips, written the same way on `<channel>/raw`.
    - `scene`: also write `foxglove.SceneUpdate` channels `<channel>/scene` (and
      `<channel>/raw/scene`) that Foxglove's 3D panel draws.
    - `channel`: topic of the refined skeletons.
    - `chunk_size`: bytes of messages per chunk (before compression); a file cut off loses at
      most its last chunk.
    - `metadata`: strings written as the metadata record `skeljax.provenance` (refined outputs:
      the provenance, `config`, `skeljax_version` and `solver`, as in the NPZ keys; see
      `skeljax._provenance`); `read_mcap_metadata` reads it back.
    """
    _load_mcap()
    path = Path(path)
    meta = {str(k): str(v) for k, v in (metadata or {}).items()}
    groups = [_group(path, channel, clips, raw=False)]
    if raw:
        groups.append(_group(path, f"{channel}/raw", raw, raw=True))
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=_COMPRESSION, enable_data_crcs=True)
        w.start(profile="", library=_library())
        # Metadata records go straight after the header, so a cut-off file keeps them.
        if meta:
            w.add_metadata(PROVENANCE_RECORD, meta)
        for g in groups:
            if g.clips:
                w.add_metadata(TOPOLOGY_RECORD, {
                    "topology": topology_to_string(g.topology), "fps": repr(g.clips[0].fps), "channel": g.topic,
                })
        skeleton_schema = w.register_schema(SCHEMA_NAME, SchemaEncoding.JSONSchema, _dumps(SKELETON_FRAME_SCHEMA))
        scene_schema = (
            w.register_schema(SCENE_SCHEMA_NAME, SchemaEncoding.JSONSchema, _dumps(SCENE_UPDATE_SCHEMA))
            if scene else None
        )
        stream = []  # (time ns, group order, channel ids, frame index, bodies)
        for order, g in enumerate(groups):
            ids = (
                w.register_channel(g.topic, MessageEncoding.JSON, skeleton_schema, g.metadata()),
                None if scene_schema is None else w.register_channel(
                    f"{g.topic}/scene", MessageEncoding.JSON, scene_schema, {"frame_id": FRAME_ID}
                ),
            )
            stream.extend((ns, order, ids, k, bodies, g.raw) for k, (ns, bodies) in enumerate(g.events()))
        stream.sort(key=lambda e: (e[0], e[1]))
        for ns, _, (skel_id, scene_id), k, bodies, is_raw in stream:
            msg = {"timestamp": _time_json(ns), "frame": k, "bodies": [_body_json(*b) for b in bodies]}
            w.add_message(skel_id, log_time=ns, data=_dumps(msg), publish_time=ns, sequence=k)
            if scene_id is not None:
                w.add_message(scene_id, log_time=ns, data=_dumps(_scene_json(ns, bodies, is_raw)),
                              publish_time=ns, sequence=k)
        w.finish()


# ---------------------------------------------------------------------------------------
# Reading: one pass over the records, tolerant of a cut-off end
# ---------------------------------------------------------------------------------------

@dataclasses.dataclass
class _Scan:
    schemas: dict[int, Schema] = dataclasses.field(default_factory=dict)
    channels: dict[int, Channel] = dataclasses.field(default_factory=dict)
    metadata: list[Metadata] = dataclasses.field(default_factory=list)
    messages: dict[int, list[Message]] = dataclasses.field(default_factory=dict)
    orphans: int = 0  # messages whose channel record was lost
    complete: bool = False  # the data section was read to its end
    damaged: bool = False  # a chunk was skipped


def _reason(e: BaseException) -> str:
    text = str(e)
    return type(e).__name__ + (f": {text}" if text else "")


def _scan(path: Path, keep: Callable[[Channel, Schema | None], bool]) -> _Scan:
    """Every schema, channel and metadata record, and the messages of the channels `keep` wants."""
    _load_mcap()
    scan = _Scan()
    try:
        f = open(path, "rb")
    except OSError as e:
        raise InputError(f"cannot open: {e.strerror}", path=path) from None
    with f:
        head = f.read(len(MAGIC))
        if head != MAGIC:
            if not head:
                what = "the file is empty"
            elif MAGIC.startswith(head):
                what = f"the file ends after {len(head)} bytes"
            else:
                what = f"it starts with {head!r}"
            raise FormatError(f"not an MCAP file: {what}, expected the MCAP magic bytes {MAGIC!r}", path=path)
        f.seek(0)
        size = os.fstat(f.fileno()).st_size
        records = StreamReader(f, validate_crcs=True, emit_chunks=True).records
        kept: set[int] = set()
        last_time: int | None = None

        def handle(r) -> None:
            nonlocal last_time
            if isinstance(r, Schema):
                scan.schemas[r.id] = r
            elif isinstance(r, Channel):
                scan.channels[r.id] = r
                if keep(r, scan.schemas.get(r.schema_id)):
                    kept.add(r.id)
            elif isinstance(r, Message):
                if r.channel_id in kept:
                    scan.messages.setdefault(r.channel_id, []).append(r)
                    last_time = r.log_time if last_time is None else max(last_time, r.log_time)
                elif r.channel_id not in scan.channels:
                    scan.orphans += 1
            elif isinstance(r, Metadata):
                scan.metadata.append(r)

        stopped: tuple[int, BaseException] | None = None
        while True:
            offset = f.tell()
            try:
                record = next(records)
            except StopIteration:
                break
            except CRCValidationError as e:
                if isinstance(e.record, DataEnd):  # all data records were read; one of them is damaged
                    if not scan.damaged:
                        warnings.warn(
                            f"{path}: the data section CRC at byte {offset} does not match: a record outside "
                            "the message chunks is damaged (every chunk passed its own CRC)",
                            stacklevel=3,
                        )
                    scan.complete = True
                    break
                stopped = (offset, e)
                break
            except _DAMAGE as e:
                stopped = (offset, e)
                break
            if isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except UnsupportedCompressionError as e:
                    raise InputError(f"cannot read a chunk at byte {offset}: {e}", path=path) from None
                except _DAMAGE as e:
                    scan.damaged = True
                    warnings.warn(
                        f"{path}: skipped a damaged chunk at byte {offset} ({_reason(e)}); its messages are lost",
                        stacklevel=3,
                    )
                    continue
                for r in inner:
                    handle(r)
            else:
                handle(record)
            if isinstance(record, (DataEnd, Footer)):
                # The data section is complete (and passed its CRC); the summary after it only
                # repeats schemas and channels and indexes them.
                scan.complete = True
                break
    if stopped is not None:
        offset, e = stopped
        n = sum(len(v) for v in scan.messages.values())
        upto = "" if last_time is None else f" up to t = {last_time / 1e9:.3f} s"
        warnings.warn(
            f"{path}: the MCAP file ends early or is damaged at byte {offset} of {size} ({_reason(e)}); "
            f"kept the {n} complete messages before it{upto}",
            stacklevel=3,
        )
    if scan.orphans:
        warnings.warn(
            f"{path}: skipped {scan.orphans} messages whose channel definition was in a damaged part of the file",
            stacklevel=3,
        )
    return scan


def _topics(scan: _Scan) -> str:
    listed = {f"{c.topic} ({_schema_name(scan, c) or 'no schema'})" for c in scan.channels.values()}
    return ", ".join(sorted(listed)) or "none"


def _schema_name(scan: _Scan, c: Channel) -> str | None:
    s = scan.schemas.get(c.schema_id)
    return None if s is None else s.name


def _pick_topic(path: Path, scan: _Scan, channel: str | None) -> str:
    """The topic to read: `channel`, or skeljax's `/skeleton`, or the body tracking MarkerArray."""
    topics = {c.topic for c in scan.channels.values()}
    if channel is not None:
        if channel not in topics:
            raise FormatError(f"no channel {channel!r}; channels: {_topics(scan)}", path=path)
        return channel
    if DEFAULT_CHANNEL in topics:
        return DEFAULT_CHANNEL
    markers = sorted({c.topic for c in scan.channels.values() if _schema_name(scan, c) == MARKER_ARRAY})
    tracking = [t for t in markers if t.rstrip("/").endswith("body_tracking_data")]
    if len(tracking) == 1 or len(markers) == 1:
        return (tracking or markers)[0]
    if markers:
        raise FormatError(
            f"several {MARKER_ARRAY} topics ({', '.join(markers)}); choose one with read_mcap(path, channel=...)",
            path=path,
        )
    raise FormatError(
        f"no skeleton channel: expected {DEFAULT_CHANNEL!r} (schema {SCHEMA_NAME}) or an Azure Kinect "
        f"body tracking topic ({MARKER_ARRAY}); channels: {_topics(scan)}",
        path=path,
    )


def read_mcap(
    path: str | os.PathLike,
    channel: str | None = DEFAULT_CHANNEL,
    topology: Topology | str | None = None,
) -> list[Clip]:
    """Read the body tracks of one channel of an MCAP file.

    **Arguments:**

    - `path`: the file.
    - `channel`: the topic: a skeljax channel (`/skeleton`, `/skeleton/raw`) or a ROS 2
      `visualization_msgs/msg/MarkerArray` body tracking topic (`/body_tracking_data`);
      `None` picks `/skeleton`, else the file's body tracking topic.
    - `topology`: the clips are reduced to it by joint name; for a skeljax channel that
      records no topology it is the topology.

    **Returns:** one `Clip` per body, in the order they were written (skeljax channels) or of
    first appearance (body tracking), with timestamps in seconds.
    """
    _load_mcap()
    path = Path(path)
    target = None if topology is None else get_topology(topology)

    def keep(c: Channel, s: Schema | None) -> bool:
        if channel is not None:
            return c.topic == channel
        return c.topic == DEFAULT_CHANNEL or (s is not None and s.name == MARKER_ARRAY)

    scan = _scan(path, keep)
    try:
        topic = _pick_topic(path, scan, channel)
    except FormatError:
        if scan.complete and not scan.damaged:
            raise
        return []  # the channel was defined in the lost part: nothing to read (and warned)
    chans = [c for c in scan.channels.values() if c.topic == topic]
    messages = sorted(
        (m for c in chans for m in scan.messages.get(c.id, ())), key=lambda m: (m.log_time, m.sequence)
    )
    name = _schema_name(scan, chans[0])
    if name == MARKER_ARRAY:
        clips = _read_markers(path, scan, chans, messages)
    elif name == SCHEMA_NAME and chans[0].message_encoding == MessageEncoding.JSON:
        clips = _read_skeljax(path, scan, chans[0], messages, target)
    else:
        raise FormatError(
            f"channel {topic!r} has schema {name!r} (encoding {chans[0].message_encoding!r}); expected "
            f"{SCHEMA_NAME} (json) or {MARKER_ARRAY} (cdr)",
            path=path,
        )
    if target is not None:
        try:
            clips = [c if c.topology == target else c.to_topology(target) for c in clips]
        except ValueError as e:
            raise InputError(str(e), path=path) from None
    return clips


def read_mcap_metadata(path: str | os.PathLike, name: str = PROVENANCE_RECORD) -> dict[str, str]:
    """The metadata record `name` of an MCAP file (default `skeljax.provenance`, what
    `write_mcap(metadata=)` wrote: a refined output's `config`, `skeljax_version`, `solver`);
    `{}` where there is none. Reads only the records before the first chunk or message, where
    `write_mcap` puts its metadata (so a cut-off file keeps it)."""
    _load_mcap()
    path = Path(path)
    try:
        f = open(path, "rb")
    except OSError as e:
        raise InputError(f"cannot open: {e.strerror}", path=path) from None
    out: dict[str, str] = {}
    with f:
        if f.read(len(MAGIC)) != MAGIC:
            raise FormatError(f"not an MCAP file: expected the MCAP magic bytes {MAGIC!r}", path=path)
        f.seek(0)
        try:
            for r in StreamReader(f, validate_crcs=True, emit_chunks=True).records:
                if isinstance(r, Metadata):
                    if r.name == name:
                        out.update(r.metadata)
                elif isinstance(r, (Chunk, Message, DataEnd, Footer)):
                    break
        except (CRCValidationError, *_DAMAGE):
            pass  # a file damaged before its first chunk: what was read (`read_mcap` warns)
    return out


def _record_topology(scan: _Scan, topic: str) -> dict[str, str]:
    for r in scan.metadata:
        if r.name == TOPOLOGY_RECORD and r.metadata.get("channel", DEFAULT_CHANNEL) == topic:
            return r.metadata
    return {}


def _guess_topology(n_joints: int) -> Topology | None:
    matches = [t for t in PRESETS.values() if t.n_joints == n_joints]
    return matches[0] if len(matches) == 1 else None


def _fps_from_times(times: np.ndarray) -> float:
    dt = np.diff(times)
    dt = dt[dt > 0]
    return float(1.0 / np.median(dt)) if dt.size else 30.0


def _float_list(value, path: Path, k: int, bid: str, field: str, n: int) -> np.ndarray:
    if not isinstance(value, list) or len(value) != n:
        got = f"{len(value)} values" if isinstance(value, list) else type(value).__name__
        raise FormatError(f"body {bid}: {field!r} needs {n} values, got {got}", path=path, frame=k)
    try:
        return np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise FormatError(
            f"body {bid}: {field!r} holds a value that is not a number or null", path=path, frame=k
        ) from None


def _read_skeljax(
    path: Path, scan: _Scan, channel: Channel, messages: list[Message], target: Topology | None
) -> list[Clip]:
    meta = {**_record_topology(scan, channel.topic), **channel.metadata}
    topology = None
    if meta.get("topology"):
        try:
            topology = get_topology(meta["topology"])
        except InputError as e:
            raise FormatError(f"channel {channel.topic!r}: bad topology metadata: {e.message}", path=path) from None
    elif target is not None:
        topology = target
    decoded = []
    for k, m in enumerate(messages):
        try:
            d = json.loads(m.data)
        except (ValueError, UnicodeDecodeError) as e:
            raise FormatError(f"message on {channel.topic!r} is not valid JSON ({e})", path=path, frame=k) from None
        if not isinstance(d, dict) or not isinstance(d.get("bodies"), list):
            raise FormatError(f"message on {channel.topic!r} has no 'bodies' list", path=path, frame=k)
        decoded.append((m.log_time, d["bodies"]))
    if topology is None:
        first = next((b for _, bodies in decoded for b in bodies if isinstance(b, dict)), None)
        n = len(first.get("positions") or ()) // 3 if first else 0
        topology = _guess_topology(n)
        if topology is None and decoded:
            raise FormatError(
                f"channel {channel.topic!r} records no topology and {n} joints match no single preset; "
                "pass topology=", path=path,
            )
    if topology is None:
        return []
    J = topology.n_joints
    tracks: dict[str, dict[str, list]] = {}
    for k, (log_time, bodies) in enumerate(decoded):
        for b in bodies:
            if not isinstance(b, dict) or "body_id" not in b:
                raise FormatError("a body has no 'body_id'", path=path, frame=k)
            bid = str(b["body_id"])
            pos = _float_list(b.get("positions"), path, k, bid, "positions", 3 * J).reshape(J, 3)
            states = _float_list(b.get("states"), path, k, bid, "states", J)
            if not np.isin(states, (NOT_TRACKED, INFERRED, TRACKED)).all():
                raise FormatError(f"body {bid}: 'states' must be 0, 1 or 2", path=path, frame=k)
            t = tracks.setdefault(bid, {"t": [], "pos": [], "states": [], "reliable": [], "confidence": [], "swapped": []})
            t["t"].append(log_time / 1e9)
            t["pos"].append(pos)
            t["states"].append(states.astype(np.int8))
            rel = b.get("reliable")
            t["reliable"].append(None if rel is None else _float_list(rel, path, k, bid, "reliable", J).astype(bool))
            conf = b.get("confidence")
            t["confidence"].append(None if conf is None else _float_list(conf, path, k, bid, "confidence", J))
            sw = b.get("swapped")
            t["swapped"].append(None if sw is None else _float_list(sw, path, k, bid, "swapped", J).astype(bool))
    try:
        order = [str(i) for i in json.loads(meta.get("bodies", "[]"))]
    except ValueError:
        order = []
    order = [i for i in order if i in tracks] + [i for i in tracks if i not in order]
    try:
        lengths = json.loads(meta["bone_lengths"]) if meta.get("bone_lengths") else {}
    except ValueError:
        raise FormatError(f"channel {channel.topic!r}: 'bone_lengths' metadata is not JSON", path=path) from None
    try:
        fps = float(meta["fps"]) if meta.get("fps") else None
    except ValueError:
        raise FormatError(f"channel {channel.topic!r}: fps metadata {meta['fps']!r} is not a number", path=path) from None
    clips = []
    for bid in order:
        t = tracks[bid]
        times = np.array(t["t"])
        states = np.stack(t["states"])
        reliable = None
        if any(r is not None for r in t["reliable"]):
            reliable = np.stack([s == TRACKED if r is None else r for r, s in zip(t["reliable"], t["states"])])
        confidence = None
        if any(c is not None for c in t["confidence"]):
            confidence = np.stack([np.full(J, np.nan) if c is None else c for c in t["confidence"]])
        swapped = None
        if any(w is not None for w in t["swapped"]):
            swapped = np.stack([np.zeros(J, bool) if w is None else w for w in t["swapped"]])
        bone_lengths = lengths.get(bid)
        clips.append(Clip(
            positions=np.stack(t["pos"]),
            states=states,
            topology=topology,
            fps=fps or _fps_from_times(times),
            timestamps=times,
            confidence=confidence,
            body_id=bid,
            source=str(path),
            bone_lengths=None if bone_lengths is None else np.array(bone_lengths, dtype=float),
            reliable=reliable,
            swapped=swapped,
        ))
    return clips


def _read_markers(path: Path, scan: _Scan, channels: list[Channel], messages: list[Message]) -> list[Clip]:
    """Azure Kinect ROS driver body tracking: MarkerArray, marker id = body * 100 + joint."""
    try:
        from mcap_ros2.decoder import DecoderFactory
    except ImportError:
        raise InputError(
            f"reading ROS 2 {MARKER_ARRAY} messages needs the mcap-ros2-support package: "
            "pip install skeljax[ros2]",
            path=path,
        ) from None
    factory = DecoderFactory()
    decoders = {}
    for c in channels:
        schema = scan.schemas.get(c.schema_id)
        try:
            decoder = factory.decoder_for(c.message_encoding, schema)
        except Exception as e:  # the vendored rosidl parser raises its own exception types
            raise FormatError(f"cannot parse the ROS 2 definition of {MARKER_ARRAY}: {_reason(e)}", path=path) from None
        if decoder is None:
            raise FormatError(
                f"topic {c.topic!r}: cannot decode {MARKER_ARRAY} with message encoding {c.message_encoding!r} "
                "(expected cdr)", path=path,
            )
        decoders[c.id] = decoder
    J = AZURE_KINECT.n_joints
    tracks: dict[int, tuple[list[float], list[np.ndarray]]] = {}
    for k, m in enumerate(messages):
        try:
            array = decoders[m.channel_id](m.data)
            markers = list(array.markers)
        except (McapError, ValueError, struct.error, IndexError, AttributeError, EOFError) as e:
            raise FormatError(f"cannot decode a {MARKER_ARRAY} message ({_reason(e)})", path=path, frame=k) from None
        frame: dict[int, np.ndarray] = {}
        stamp = None
        for marker in markers:
            if marker.action != 0:  # ADD; the driver publishes no deletions
                continue
            body, joint = divmod(int(marker.id), 100)
            if joint >= J:
                raise FormatError(
                    f"marker id {marker.id} gives joint index {joint}, but k4abt has {J} joints "
                    "(expected id = body * 100 + joint)", path=path, frame=k, joint=joint,
                )
            p = marker.pose.position
            frame.setdefault(body, np.full((J, 3), np.nan))[joint] = np.array([p.x, p.y, p.z]) * AZURE_TO_SKELJAX
            s = marker.header.stamp
            if stamp is None and (s.sec or s.nanosec):
                stamp = s.sec + s.nanosec * 1e-9
        t = m.log_time / 1e9 if stamp is None else stamp  # the capture time the driver stamps
        for body, pos in frame.items():
            times, frames = tracks.setdefault(body, ([], []))
            times.append(t)
            frames.append(pos)
    clips = []
    for body, (times, frames) in tracks.items():
        ts = np.array(times)
        clips.append(Clip(
            positions=np.stack(frames),
            states=None,  # tracked where present; Clip marks the NaN joints not tracked
            topology=AZURE_KINECT,
            fps=_fps_from_times(ts),
            timestamps=ts,
            body_id=body,
            source=str(path),
        ))
    return clips


# ---------------------------------------------------------------------------------------
# Registration
# ---------------------------------------------------------------------------------------

def _read(path: Path, topology: Topology | None) -> list[Clip]:
    return read_mcap(path, channel=None, topology=topology)


def _write(path: Path, clips: list[Clip], **options) -> None:
    write_mcap(path, clips, **options)


def _sniff(path: Path, head: bytes) -> bool:
    # A file named .mcap is claimed too, so that the reader says what is wrong with it.
    return head.startswith(MAGIC) or path.suffix.lower() == ".mcap"


FORMAT = Format(
    name="mcap",
    extensions=(".mcap",),
    read=_read,
    write=_write,
    sniff=_sniff,
    description="MCAP: skeljax JSON skeleton channels with a Foxglove 3D scene (write/read); "
    "Azure Kinect ROS 2 body tracking MarkerArray (read)",
    read_metadata=read_mcap_metadata,
    writes_raw=True,
)
