"""`episodes.mcap`: the canonical recording, written and read back.

One channel per stream (`/observation`, `/action`, `/step`, `/episode`), protobuf messages
(pipeline.data.proto) whose FileDescriptorSet is the schema record, zstd chunks, full
indexes and a summary. Log time is a fixed epoch plus dataset time: episodes are laid end to
end, one step (1/fps) apart, from LOG_TIME_EPOCH (2000-01-01T00:00:00Z; the data's wall time
is not known for recorded demonstrations, and a fixed base keeps the file a function of the
data alone), so every timeline is monotonic; the time within an episode is
`frame_index / fps`, the Parquet table's `timestamp`. An MCAP metadata record named
`bridger` carries the dataset description (fps, dims, env id) and the time base
(`time_base`, `log_time_epoch_ns`, `log_time_step_ns`) as strings. Files written before the
epoch started rows at 1 ns; the reader takes neither for granted.

Where the dataset names its dimensions, the `/observation` and `/action` channels' metadata
carries them (`names`, a JSON list, beside `dim`), and `/observation/named` and
`/action/named` (bridger.named.Observation / Action, one float field per name) carry the same
values under those names, for viewers that label only what the schema names. Where the
names include world positions, `/scene/keypoints` (foxglove.PointCloud, one colour a point)
and `/tf` (foxglove.FrameTransforms: "world" -> a frame per point, named after it) put them
in Foxglove's 3D panel.

Where the dataset has them, `/episode/initial_state` (bridger.InitialState, at each
episode's first step) holds the state it started from, and `/camera/NAME`
(foxglove.CompressedImage, frame_id NAME, format "jpeg") one frame a step, logged at the
step's time, so Foxglove's Image panel and Rerun show them next to the plots.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from pipeline.data import proto
from pipeline.data.steps import DataError, Steps

CHANNELS = {"/observation": "Observation", "/action": "Action", "/step": "StepResult",
            "/episode": "EpisodeStart"}
METADATA_NAME = "bridger"
PROFILE = ""  # no ROS profile: plain protobuf


LOG_TIME_EPOCH = "2000-01-01T00:00:00Z"
LOG_TIME_EPOCH_NS = 946_684_800 * 1_000_000_000     # LOG_TIME_EPOCH in ns since 1970 (UTC)
TIME_BASE = (f"log_time = publish_time = {LOG_TIME_EPOCH} + dataset time: episodes end to end, "
             "row r at r * log_time_step_ns (1/fps rounded to ns); time within an episode = "
             "frame_index / fps; the data's wall-clock time is not recorded")


def log_step_ns(fps: float) -> int:
    """The nanoseconds between consecutive rows: 1/fps, rounded."""
    return int(round(1e9 / fps))


def log_times_fit(n_rows: int, fps: float) -> bool:
    """Whether `n_rows` rows at `fps` get distinct 64-bit log times after the epoch."""
    step = log_step_ns(fps)
    return step >= 1 and LOG_TIME_EPOCH_NS + n_rows * step < 2 ** 63


def log_times(n_rows: int, fps: float) -> np.ndarray:
    """(N,) int64 nanoseconds since 1970: row r is logged at LOG_TIME_EPOCH + r / fps."""
    return LOG_TIME_EPOCH_NS + np.arange(n_rows, dtype=np.int64) * log_step_ns(fps)


def _register(writer: Writer, steps: Steps, names: dict[str, list[str] | None]) -> dict[str, int]:
    schema_data = proto.file_descriptor_set()
    dims = {"/observation": steps.obs_dim, "/action": steps.action_dim}
    ids = {}
    for topic, message in CHANNELS.items():
        schema_id = writer.register_schema(name=f"{proto.PACKAGE}.{message}", encoding="protobuf",
                                           data=schema_data)
        meta = {"dim": str(dims[topic])} if topic in dims else {}
        if names.get(topic):
            meta["names"] = json.dumps(list(names[topic]))
        ids[topic] = writer.register_channel(topic=topic, message_encoding="protobuf",
                                             schema_id=schema_id, metadata=meta)
    return ids


NAMED_SUFFIX = "/named"


def _named_vector_messages(writer: Writer, ids: dict, names: dict[str, list[str] | None]) -> dict:
    """{topic: (message class, field names)} of the `/observation/named`, `/action/named`
    channels registered for the vectors whose names are known."""
    out = {}
    for topic, message in (("/observation", "Observation"), ("/action", "Action")):
        if not names.get(topic):
            continue
        cls, schema, fields = proto.named_vector(message, list(names[topic]))
        sid = writer.register_schema(name=f"{proto.NAMED_PACKAGE}.{message}", encoding="protobuf", data=schema)
        ids[topic + NAMED_SUFFIX] = writer.register_channel(
            topic=topic + NAMED_SUFFIX, message_encoding="protobuf", schema_id=sid,
            metadata={"names": json.dumps(list(names[topic])), "fields": json.dumps(fields)})
        out[topic] = (cls, fields)
    return out


def _named(cls, fields: list[str], e: int, i: int, values: list[float]) -> bytes:
    msg = cls(episode_index=e, frame_index=i)
    for f, v in zip(fields, values):
        setattr(msg, f, v)
    return msg.SerializeToString()


def _episode_messages(steps: Steps, bounds: np.ndarray) -> list[bytes]:
    out = []
    for e, (start, end) in enumerate(bounds):
        seed = steps.seeds[e] if e < len(steps.seeds) else None
        out.append(proto.EpisodeStart(episode_index=e, num_steps=int(end - start),
                                      seed=int(seed or 0), has_seed=seed is not None
                                      ).SerializeToString())
    return out


KEYPOINTS_TOPIC = "/scene/keypoints"
TF_TOPIC = "/tf"
INITIAL_STATE_TOPIC = "/episode/initial_state"
CAMERA_PREFIX = "/camera/"


def _initial_state_message(e: int, state: dict) -> bytes:
    return proto.InitialState(episode_index=e, keys=list(state), sizes=[len(v) for v in state.values()],
                              values=np.concatenate(list(state.values())).tolist()).SerializeToString()


def _initial_state_dict(msg) -> dict:
    out, at = {}, 0
    for key, size in zip(msg.keys, msg.sizes):
        out[key] = np.asarray(msg.values[at:at + size], dtype=np.float64)
        at += size
    return out


def write_mcap(path: str | Path, steps: Steps, fps: float, description: dict[str, str],
               progress: Callable[[int], None] | None = None, chunk_size: int = 1 << 20,
               obs_names: list[str] | None = None, cameras_info: dict | None = None,
               action_names: list[str] | None = None) -> None:
    """Write `steps` to `path`. `description` goes into the `bridger` metadata record, with
    the time base. `obs_names` and `action_names` (one a dimension, or None) go into the
    vector channels' metadata and name the fields of `/observation/named`, `/action/named`.
    Where `obs_names` name world positions (P_x, P_y, P_z), a `/scene/keypoints` channel
    (foxglove.PointCloud, frame "world", one message a step, a colour a point) carries them
    for Foxglove's 3D panel, its channel metadata listing the points and their colours in
    order, and `/tf` (foxglove.FrameTransforms, one message a step) a frame per point, a
    child of "world", at the point.

    `progress(n)` is called with the number of rows written since the last call.
    """
    from pipeline.data.foxglove import (CompressedImage, FrameTransforms, PointCloud, colour_hex,  # noqa: PLC0415
                                        compressed_image, descriptor_set, frame_transforms, keypoint_groups,
                                        point_cloud, point_colours)

    names = {"/observation": obs_names if obs_names and len(obs_names) == steps.obs_dim else None,
             "/action": action_names if action_names and len(action_names) == steps.action_dim else None}
    groups = keypoint_groups(names["/observation"])
    cols = [i for _, triple in groups for i in triple]
    point_names = [name for name, _ in groups]
    rgba = point_colours(len(groups))
    if not log_times_fit(len(steps), fps):
        raise DataError(f"{path}: {len(steps)} rows at fps {fps} do not fit 64-bit nanosecond log times")
    times = log_times(len(steps), fps).tolist()
    bounds = steps.episode_bounds()
    ep_msgs = _episode_messages(steps, bounds)
    obs, act = steps.observation.tolist(), steps.action.tolist()
    ep_idx, frame = steps.episode_index.tolist(), steps.frame_index.tolist()
    reward = steps.reward.tolist()
    term, trunc, succ = steps.terminated.tolist(), steps.truncated.tolist(), steps.success.tolist()
    with open(path, "wb") as f:
        writer = Writer(f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library="bridger")
        ids = _register(writer, steps, names)
        named = _named_vector_messages(writer, ids, names)
        if groups:
            sid = writer.register_schema(name="foxglove.PointCloud", encoding="protobuf",
                                         data=descriptor_set(PointCloud))
            ids[KEYPOINTS_TOPIC] = writer.register_channel(
                topic=KEYPOINTS_TOPIC, message_encoding="protobuf", schema_id=sid,
                metadata={"frame": "world", "points": ",".join(point_names),
                          "colors": ",".join(colour_hex(c) for c in rgba)})
            sid = writer.register_schema(name="foxglove.FrameTransforms", encoding="protobuf",
                                         data=descriptor_set(FrameTransforms))
            ids[TF_TOPIC] = writer.register_channel(
                topic=TF_TOPIC, message_encoding="protobuf", schema_id=sid,
                metadata={"root": "world", "frames": ",".join(point_names)})
        if steps.initial_states:
            sid = writer.register_schema(name=f"{proto.PACKAGE}.InitialState", encoding="protobuf",
                                         data=proto.file_descriptor_set())
            ids[INITIAL_STATE_TOPIC] = writer.register_channel(
                topic=INITIAL_STATE_TOPIC, message_encoding="protobuf", schema_id=sid, metadata={})
        cameras = sorted(steps.frames)
        formats = {cam: str(((cameras_info or {}).get(cam) or {}).get("format", "jpeg")) for cam in cameras}
        if cameras:
            sid = writer.register_schema(name="foxglove.CompressedImage", encoding="protobuf",
                                         data=descriptor_set(CompressedImage))
            for cam in cameras:
                ids[CAMERA_PREFIX + cam] = writer.register_channel(
                    topic=CAMERA_PREFIX + cam, message_encoding="protobuf", schema_id=sid,
                    metadata={"frame": cam, "format": formats[cam]})
        writer.add_metadata(METADATA_NAME, {**{k: str(v) for k, v in description.items()},
                                            "time_base": TIME_BASE, "log_time_epoch": LOG_TIME_EPOCH,
                                            "log_time_epoch_ns": str(LOG_TIME_EPOCH_NS),
                                            "log_time_step_ns": str(log_step_ns(fps))})
        starts = set(bounds[:, 0].tolist())
        for r in range(len(steps)):
            t, e, i = times[r], ep_idx[r], frame[r]
            if r in starts:
                writer.add_message(ids["/episode"], t, ep_msgs[e], t, sequence=e)
                if steps.initial_states:
                    writer.add_message(ids[INITIAL_STATE_TOPIC], t,
                                       _initial_state_message(e, steps.initial_states[e]), t, sequence=e)
            writer.add_message(ids["/observation"], t, proto.Observation(
                episode_index=e, frame_index=i, values=obs[r]).SerializeToString(), t, sequence=r)
            writer.add_message(ids["/action"], t, proto.Action(
                episode_index=e, frame_index=i, values=act[r]).SerializeToString(), t, sequence=r)
            writer.add_message(ids["/step"], t, proto.StepResult(
                episode_index=e, frame_index=i, reward=reward[r], terminated=term[r],
                truncated=trunc[r], success=succ[r]).SerializeToString(), t, sequence=r)
            for topic, values in (("/observation", obs), ("/action", act)):
                if topic in named:
                    writer.add_message(ids[topic + NAMED_SUFFIX], t, _named(*named[topic], e, i, values[r]),
                                       t, sequence=r)
            if groups:
                xyz = steps.observation[r, cols].reshape(len(groups), 3)
                writer.add_message(ids[TF_TOPIC], t, frame_transforms(t, "world", point_names, xyz), t, sequence=r)
                writer.add_message(ids[KEYPOINTS_TOPIC], t, point_cloud(t, xyz, "world", rgba), t, sequence=r)
            for cam in cameras:
                writer.add_message(ids[CAMERA_PREFIX + cam], t,
                                   compressed_image(t, steps.frames[cam][r], cam, formats[cam]), t, sequence=r)
            if progress and (r + 1) % 1000 == 0:
                progress(1000)
        writer.finish()
    if progress:
        progress(len(steps) % 1000)


def _decode_all(path: Path) -> tuple[dict[str, list], dict[str, str]]:
    """Decode every message, grouped by topic, and the `bridger` metadata record."""
    from pipeline.data.foxglove import CompressedImage  # noqa: PLC0415

    classes = {topic: getattr(proto, name) for topic, name in CHANNELS.items()}
    by_topic: dict[str, list] = {topic: [] for topic in CHANNELS}
    by_topic[INITIAL_STATE_TOPIC] = []
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.topic == INITIAL_STATE_TOPIC:
                by_topic[INITIAL_STATE_TOPIC].append(proto.InitialState.FromString(message.data))
                continue
            if channel.topic.startswith(CAMERA_PREFIX):
                img = CompressedImage.FromString(message.data)
                by_topic.setdefault(channel.topic, []).append((message.log_time, img.data))
                continue
            if channel.topic not in classes:
                continue
            want = f"{proto.PACKAGE}.{CHANNELS[channel.topic]}"
            if schema is None or schema.encoding != "protobuf" or schema.name != want:
                raise DataError(f"{path}: channel {channel.topic} has schema "
                                f"{getattr(schema, 'name', None)!r}, expected protobuf {want}")
            by_topic[channel.topic].append(classes[channel.topic].FromString(message.data))
        f.seek(0)
        meta = {}
        for record in make_reader(f).iter_metadata():
            if record.name == METADATA_NAME:
                meta = dict(record.metadata)
    return by_topic, meta


def _vectors(msgs: list, topic: str, path: Path) -> np.ndarray:
    if not msgs:
        raise DataError(f"{path}: channel {topic} has no messages")
    dims = {len(m.values) for m in msgs}
    if len(dims) != 1:
        raise DataError(f"{path}: channel {topic} mixes vector lengths {sorted(dims)}")
    return np.array([m.values for m in msgs], dtype=np.float32)


def _in_order(msgs: list) -> list:
    return sorted(msgs, key=lambda m: (m.episode_index, m.frame_index))


def read_mcap(path: str | Path) -> tuple[Steps, dict[str, str]]:
    """Rebuild the step table from an MCAP file written by `write_mcap`.

    Returns (steps, description). Raises DataError naming the file when it is truncated,
    corrupt, or its channels disagree with one another.
    """
    path = Path(path)
    try:
        by_topic, meta = _decode_all(path)
    except DataError:
        raise
    except Exception as exc:  # the mcap reader raises many types on damaged input
        raise DataError(f"{path}: not a readable MCAP file ({type(exc).__name__}: {exc})") from exc
    obs_m, act_m = _in_order(by_topic["/observation"]), _in_order(by_topic["/action"])
    step_m, ep_m = _in_order(by_topic["/step"]), by_topic["/episode"]
    if not (len(obs_m) == len(act_m) == len(step_m)):
        raise DataError(f"{path}: {len(obs_m)} observations, {len(act_m)} actions and "
                        f"{len(step_m)} step results; they must match")
    keys = [(m.episode_index, m.frame_index) for m in obs_m]
    if keys != [(m.episode_index, m.frame_index) for m in act_m] or \
            keys != [(m.episode_index, m.frame_index) for m in step_m]:
        raise DataError(f"{path}: /observation, /action and /step cover different steps")
    ep_m = sorted(ep_m, key=lambda m: m.episode_index)
    fps = float(meta.get("fps", 0) or 0)
    if fps <= 0:
        raise DataError(f"{path}: metadata record '{METADATA_NAME}' lacks a positive fps")
    frame = np.array([k[1] for k in keys], dtype=np.int32)
    steps = Steps(
        episode_index=np.array([k[0] for k in keys], dtype=np.int32), frame_index=frame,
        timestamp=frame / fps, observation=_vectors(obs_m, "/observation", path),
        action=_vectors(act_m, "/action", path),
        reward=np.array([m.reward for m in step_m], dtype=np.float64),
        terminated=np.array([m.terminated for m in step_m], dtype=bool),
        truncated=np.array([m.truncated for m in step_m], dtype=bool),
        success=np.array([m.success for m in step_m], dtype=bool),
        seeds=[int(m.seed) if m.has_seed else None for m in ep_m])
    _check_episodes(steps, ep_m, path)
    states = sorted(by_topic[INITIAL_STATE_TOPIC], key=lambda m: m.episode_index)
    steps.initial_states = [_initial_state_dict(m) for m in states]
    for topic, frames in by_topic.items():
        if topic.startswith(CAMERA_PREFIX):
            frames.sort(key=lambda x: x[0])         # log time: one step, 1/fps, apart
            steps.frames[topic[len(CAMERA_PREFIX):]] = [data for _t, data in frames]
    return steps, meta


def _check_episodes(steps: Steps, ep_msgs: list, path: Path) -> None:
    lengths = np.bincount(steps.episode_index) if len(steps) else np.array([])
    declared = [m.num_steps for m in ep_msgs]
    if declared != lengths.tolist():
        raise DataError(f"{path}: /episode declares {len(declared)} episodes with lengths that "
                        f"differ from the {len(lengths)} episodes in /observation")


def description_for(meta: dict) -> dict[str, str]:
    """The `bridger` metadata record for a dataset's meta.json: its identity, not its stats."""
    keep = ("name", "env_id", "fps", "obs_dim", "action_dim", "num_episodes", "num_steps")
    out = {k: str(meta[k]) for k in keep if k in meta}
    out["provenance"] = json.dumps(meta.get("provenance", {}), sort_keys=True)
    return out


def read_episode_seeds(path: str | Path) -> list[int | None]:
    """The reset seed of each episode (None where unknown), from the `/episode` channel
    only (the seeds are not in steps.parquet). DataError naming the file when unreadable."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            msgs = [proto.EpisodeStart.FromString(message.data) for _s, _c, message
                    in make_reader(f).iter_messages(topics=["/episode"], log_time_order=False)]
    except FileNotFoundError:
        raise DataError(f"{path}: missing") from None
    except Exception as exc:  # the mcap reader raises many types on damaged input
        raise DataError(f"{path}: not a readable MCAP file ({type(exc).__name__}: {exc})") from exc
    msgs.sort(key=lambda m: m.episode_index)
    return [int(m.seed) if m.has_seed else None for m in msgs]
