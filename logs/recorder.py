"""Record a run into one MCAP file that survives the run crashing or being killed.

The layout (topics, schemas, time base) is described in `logs.schemas`. Durability: the
MCAP writer keeps the open chunk in memory and writes only whole records (a finished chunk,
its message index, a metadata record); every such write is pushed to the OS at once, and the
open chunk is closed when it reaches `chunk_size` bytes or when `flush_every_s` of log time
has passed since the last flush. A process killed with SIGKILL therefore loses at most the
open chunk; `logs.reader.read_flight(path, recover=True)` reads every finished one back.
(The OS page cache survives a killed process; surviving a power cut would need an fsync.)
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import register_schema as register_protobuf_schema

from orthonav.logs import schemas as s
from orthonav.nav import messages as m
from orthonav.nav.errors import ConfigError, LogError
from orthonav.nav.geo import LocalFrame
from orthonav.nav.provenance import orthonav_version

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


class _FlushingStream:
    """Pass-through file whose every write reaches the OS immediately (see module doc)."""

    def __init__(self, f: BinaryIO):
        self._f = f

    def write(self, data) -> int:
        n = self._f.write(data)
        self._f.flush()
        return n

    def tell(self) -> int:
        return self._f.tell()

    def flush(self) -> None:
        self._f.flush()


class Recorder:
    """Writes nav messages and run diagnostics to one MCAP file (a context manager).

    `metadata` is recorded as-is (JSON values: the scenario as run, seeds, map and weights
    checksums, `provenance()`); `frame` is the local NED frame the positions are in, needed to
    show them as lat/lon. `image_format` "png" keeps camera frames lossless (replay and
    re-matching see the same pixels); "jpeg" is smaller but lossy.
    """

    def __init__(self, path: str | Path, frame: LocalFrame, metadata: dict | None = None, *,
                 chunk_size: int = 256 * 1024, flush_every_s: float | None = 1.0,
                 image_format: str = "png", compression: str = "zstd", start_unix_ns: int | None = None):
        if not isinstance(frame, LocalFrame):
            raise ConfigError(f"Recorder.frame: expected a nav.geo.LocalFrame, got {type(frame).__name__}")
        if not isinstance(chunk_size, int) or not 1024 <= chunk_size <= 64 * 2**20:
            raise ConfigError(f"Recorder.chunk_size: expected an int of bytes in [1 KiB, 64 MiB], got {chunk_size!r}")
        if flush_every_s is not None and not (isinstance(flush_every_s, (int, float)) and flush_every_s > 0):
            raise ConfigError(f"Recorder.flush_every_s: expected seconds > 0 or None, got {flush_every_s!r}")
        if image_format not in s.IMAGE_FORMATS:
            raise ConfigError(f"Recorder.image_format: expected one of {s.IMAGE_FORMATS}, got {image_format!r}")
        if compression not in _COMPRESSION:
            raise ConfigError(f"Recorder.compression: expected one of {sorted(_COMPRESSION)}, got {compression!r}")
        if metadata is not None and not isinstance(metadata, dict):
            raise ConfigError(f"Recorder.metadata: expected a dict, got {type(metadata).__name__}")
        if start_unix_ns is not None and not (isinstance(start_unix_ns, int) and start_unix_ns >= 0):
            raise ConfigError(f"Recorder.start_unix_ns: expected the Unix time of t = 0 in ns (an int >= 0), got {start_unix_ns!r}")
        self.path = Path(path)
        self.frame = frame
        # Log times are Unix time (t = 0 at this instant), so viewers show dates, not 1970.
        self.start_ns = s.utc_ns(s.DEFAULT_START_UTC) if start_unix_ns is None else start_unix_ns
        self._next_tf_t = 0.0
        self._truth: m.TruthState | None = None  # the last truth sample, for the error display channel
        self.image_format = image_format
        self._flush_ns = None if flush_every_s is None else int(flush_every_s * 1e9)
        try:
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise LogError(f"{self.path}: cannot create the recording: {exc.strerror}") from exc
        try:
            self._start(frame, metadata or {}, chunk_size, compression)
        except OSError as exc:
            self._file.close()
            raise LogError(f"{self.path}: cannot start the recording ({exc.strerror or exc}): the disk is full or a "
                           "file-size limit was reached") from None
        except BaseException:
            self._file.close()
            raise

    def _start(self, frame: LocalFrame, metadata: dict, chunk_size: int, compression: str) -> None:
        self._writer = McapWriter(_FlushingStream(self._file), chunk_size=chunk_size,
                                  compression=_COMPRESSION[compression])
        self._writer.start(profile="", library=f"orthonav {orthonav_version()}; {LIBRARY_IDENTIFIER}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._last_flush_ns = self.start_ns
        self._last_t = 0.0
        self._image_seq = 0
        self._closed = False
        self.write_error: LogError | None = None  # set by the first write the OS refused
        self.counts: dict[str, int] = {}
        self._dispatch = {
            m.ImuSample: self._write_lossless, m.BaroSample: self._write_lossless,
            m.HeadingSample: self._write_lossless, m.GpsFix: self._write_gps,
            m.AbsoluteFix: self._write_fix, m.NavEstimate: self._write_estimate,
            m.TruthState: self._write_truth, m.CameraFrame: self._write_camera,
        }
        self._writer.add_metadata("orthonav", {
            "format": s.FORMAT_NAME, "format_version": s.FORMAT_VERSION,
            "frame": json.dumps(s.frame_to_dict(frame)),
            "time": "log_time_ns = start_unix_ns + round(t * 1e9), t = seconds since the scenario start",
            "start_unix_ns": str(self.start_ns),
            "heights": "metres above the WGS84 ellipsoid (no geoid model)",
            "pose_frame": f"{s.POSE_FRAME_ID}: local NED at the frame origin; body FRD; quaternion body->NED",
            "image_format": self.image_format,
        })
        self.add_metadata("run", metadata)

    # ------------------------------------------------------------------ public API
    def write(self, msg: Any) -> None:
        """Record one nav message (dispatch on its type)."""
        self._check_open()
        handler = self._dispatch.get(type(msg))
        if handler is None:
            raise LogError(f"{self.path}: cannot record a {type(msg).__name__}; expected one of "
                           f"{sorted(c.__name__ for c in self._dispatch)}")
        handler(msg)

    def write_rejection(self, t: float, reason: str, detail: dict | None = None) -> None:
        """A fix or measurement the pipeline refused (never silently dropped)."""
        self._write_log_record(s.RejectionRecord(float(t), str(reason), dict(detail or {})))

    def write_event(self, t: float, kind: str, detail: dict | None = None) -> None:
        """Something that happened in the run: GPS denied, fault injected, run failed, ..."""
        self._write_log_record(s.Event(float(t), str(kind), dict(detail or {})))

    def write_autopilot(self, t: float, kind: str, boot_s: float, fields: dict) -> None:
        """A message the autopilot in the loop sent (`s.AutopilotMessage`)."""
        self._write_log_record(s.AutopilotMessage(float(t), str(kind), float(boot_s), dict(fields)))

    def write_status(self, t: float, status: m.EstimatorStatus | str, reason: str = "",
                     detail: dict | None = None) -> None:
        """An estimator health report."""
        try:
            value = m.EstimatorStatus(status).value
        except ValueError:
            raise LogError(f"write_status.status: expected one of {[e.value for e in m.EstimatorStatus]}, "
                           f"got {status!r}") from None
        self._write_log_record(s.StatusRecord(float(t), value, str(reason), dict(detail or {})))

    def write_overlay(self, t: float, image: np.ndarray, fmt: str = "jpeg", topic: str = s.TOPIC_OVERLAY) -> None:
        """A match-visualisation image (display only; not read back)."""
        self._check_open()
        data = s.encode_image(image, fmt)
        self._add_protobuf(topic, s.compressed_image(float(t), data, fmt, "overlay", self.start_ns), float(t))

    def add_metadata(self, name: str, data: dict) -> None:
        """An MCAP metadata record; values are stored as JSON text (read back by the reader)."""
        self._check_open()
        if name == "orthonav":
            raise LogError("metadata name 'orthonav' is reserved for the file format record")
        if not isinstance(data, dict):
            raise LogError(f"metadata {name!r}: expected a dict, got {type(data).__name__}")
        self._writer.add_metadata(name, {str(k): json.dumps(s.jsonable(v, f"metadata.{name}.{k}"),
                                                            allow_nan=False) for k, v in data.items()})

    def flush(self) -> None:
        """Close the open chunk and push it to the OS now."""
        self._check_open()
        self._writer.flush()

    def close(self) -> None:
        """Write the summary and footer (an unclosed file still reads with recover=True). After a
        failed write there is nothing more to write: the file is closed as it is."""
        if self._closed:
            return
        self._closed = True
        if self.write_error is not None:
            with contextlib.suppress(OSError):
                self._file.close()
            return
        try:
            self._writer.finish()
        except OSError as exc:
            raise self._failed(exc) from None
        finally:
            with contextlib.suppress(OSError):
                self._file.close()

    def _failed(self, exc: OSError) -> LogError:
        """A write the OS refused (a full disk, a file-size limit): recording stops here, and what
        was written before it reads as a truncated recording."""
        self.write_error = LogError(f"{self.path}: cannot write the recording ({exc.strerror or exc}): the disk is full "
                                    "or a file-size limit was reached; what was recorded before reads as a truncated "
                                    "recording (orthonav replay scores it 'truncated')")
        return self.write_error

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc is not None and not self._closed and self.write_error is None:
            # A failed run keeps everything so far and says how it ended.
            self.write_event(self._last_t, "run_failed", {"error": f"{exc_type.__name__}: {exc}"})
        self.close()

    # ------------------------------------------------------------------ channels
    def _check_open(self) -> None:
        if self.write_error is not None:
            raise self.write_error
        if self._closed:
            raise LogError(f"{self.path}: the recording is closed")

    def _channel(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes | None,
                 message_encoding: str, protobuf_cls: type | None = None) -> int:
        channel = self._channels.get(topic)
        if channel is not None:
            return channel
        schema_id = self._schemas.get(schema_name)
        if schema_id is None:
            if protobuf_cls is not None:
                schema_id = register_protobuf_schema(self._writer, protobuf_cls)
            else:
                schema_id = self._writer.register_schema(schema_name, schema_encoding, schema_data)
            self._schemas[schema_name] = schema_id
        channel = self._writer.register_channel(topic, message_encoding, schema_id)
        self._channels[topic] = channel
        return channel

    def _add(self, channel: int, topic: str, t: float, data: bytes, sequence: int = 0) -> None:
        ns = s.log_time_ns(t, f"{topic} message time", self.start_ns)
        try:
            self._writer.add_message(channel_id=channel, log_time=ns, data=data, publish_time=ns, sequence=sequence)
            if self._flush_ns is not None and ns - self._last_flush_ns >= self._flush_ns:
                self._writer.flush()
                self._last_flush_ns = ns
        except OSError as exc:
            raise self._failed(exc) from None
        self.counts[topic] = self.counts.get(topic, 0) + 1
        self._last_t = max(self._last_t, t)

    def _add_json(self, topic: str, cls: type, record: dict, t: float, extra_schema: dict | None = None) -> None:
        name = s.SCHEMA_PREFIX + s.record_name(cls)
        schema = None if name in self._schemas else s.json_schema(cls, extra_schema)
        channel = self._channel(topic, name, SchemaEncoding.JSONSchema, schema, MessageEncoding.JSON)
        self._add(channel, topic, t, s.dumps(record, topic))

    def _add_protobuf(self, topic: str, msg: Any, t: float, sequence: int = 0) -> None:
        cls = type(msg)
        channel = self._channel(topic, cls.DESCRIPTOR.full_name, "protobuf", None, MessageEncoding.Protobuf, cls)
        self._add(channel, topic, t, msg.SerializeToString(), sequence)

    def _write_log_record(self, rec: Any) -> None:
        self._check_open()
        _, topic = s.LOG_RECORDS[s.record_name(type(rec))]
        self._add_json(topic, type(rec), s.to_record(rec), rec.t)

    # ------------------------------------------------------------------ per type
    def _write_lossless(self, msg: Any, t: float | None = None) -> None:
        name = type(msg).__name__
        self._add_json(s.LOSSLESS_TOPICS[name], type(msg), s.to_record(msg), msg.t if t is None else t)

    def _geodetic(self, ned: np.ndarray) -> np.ndarray:
        return self.frame.ned_to_geodetic(ned)

    def _write_gps(self, msg: m.GpsFix) -> None:
        self._write_lossless(msg)
        self._add_protobuf(s.TOPIC_GPS_FIX, s.location_fix(msg.t, self._geodetic(msg.position_ned), msg.cov_position,
                                                           "gps", "gps", velocity_ned=msg.velocity_ned,
                                                           start_ns=self.start_ns), msg.t)

    def _write_fix(self, msg: m.AbsoluteFix) -> None:
        # Logged when the estimator could first use it (arrival); stamped with the capture time.
        self._write_lossless(msg, msg.t_arrival)
        self._add_protobuf(s.fix_topic(msg.source), s.location_fix(msg.t, self._geodetic(msg.position_ned),
                                                                   msg.cov_position, "fix", msg.source,
                                                                   start_ns=self.start_ns), msg.t_arrival)

    def _write_estimate(self, msg: m.NavEstimate) -> None:
        self._write_lossless(msg)
        fix = s.location_fix(msg.t, self._geodetic(msg.position_ned), msg.cov_position, "estimate", "estimate",
                             velocity_ned=msg.velocity_ned, yaw_rad=s.yaw_of(msg.attitude), start_ns=self.start_ns)
        self._add_protobuf(s.TOPIC_ESTIMATE_FIX, fix, msg.t)
        self._write_pose(s.TOPIC_ESTIMATE_POSE, msg.t, msg.position_ned, msg.attitude)
        if self._truth is not None and self._truth.t == msg.t:
            self._write_error(msg, self._truth)

    def _write_truth(self, msg: m.TruthState) -> None:
        self._write_lossless(msg)
        geo = np.array([msg.lat_deg, msg.lon_deg, msg.height_m])
        fix = s.location_fix(msg.t, geo, np.zeros((3, 3)), "truth", "truth", velocity_ned=msg.velocity_ned,
                             yaw_rad=s.yaw_of(msg.attitude), start_ns=self.start_ns)
        self._add_protobuf(s.TOPIC_TRUTH_FIX, fix, msg.t)
        self._write_pose(s.TOPIC_TRUTH_POSE, msg.t, msg.position_ned, msg.attitude)
        self._truth = msg

    def _write_error(self, est: m.NavEstimate, truth: m.TruthState) -> None:
        """The error a run is scored on, as a plottable channel (Foxglove's Plot panel cannot
        subtract two topics)."""
        d = est.position_ned - truth.position_ned
        cov = est.covariance[:2, :2]
        sigma = math.sqrt(max(float(np.linalg.eigvalsh(cov)[-1]), 0.0)) if np.isfinite(cov).all() else math.nan
        record = {"t": est.t, "horizontal_m": math.hypot(d[0], d[1]), "vertical_m": float(d[2])}
        if math.isfinite(sigma):
            record["sigma3_h_m"] = 3.0 * sigma
        channel = self._channel(s.TOPIC_ERROR, s.ERROR_SCHEMA["title"], SchemaEncoding.JSONSchema,
                                json.dumps(s.ERROR_SCHEMA).encode(), MessageEncoding.JSON)
        self._add(channel, s.TOPIC_ERROR, est.t, s.dumps(record, s.TOPIC_ERROR))

    def _write_pose(self, topic: str, t: float, position_ned: np.ndarray, attitude: np.ndarray) -> None:
        """A PoseInFrame in "ned", after the /tf that places "ned" in "map" (sent once a second of
        log time, so a viewer that opens the file in the middle still finds one nearby)."""
        if t >= self._next_tf_t:
            self._add_protobuf(s.TOPIC_TF, s.map_to_ned(t, self.start_ns), t)
            self._next_tf_t = math.floor(t) + 1.0
        self._add_protobuf(topic, s.pose_in_frame(t, position_ned, attitude, self.start_ns), t)

    def _write_camera(self, msg: m.CameraFrame) -> None:
        # Pixels go once, into the displayable image; the side record pairs with it by sequence.
        seq = self._image_seq
        self._image_seq += 1
        data = s.encode_image(msg.image, self.image_format)
        self._add_protobuf(s.TOPIC_CAMERA, s.compressed_image(msg.t, data, self.image_format, start_ns=self.start_ns), msg.t,
                           sequence=seq)
        record = s.to_record(msg)
        record.update(image_sequence=seq, image_format=self.image_format, shape=list(msg.image.shape),
                      valid_png=s.encode_mask(msg.valid))
        self._add_json(s.LOSSLESS_TOPICS["CameraFrame"], m.CameraFrame, record, msg.t, s.CAMERA_SIDE_FIELDS)


def file_checksum(path: str | Path) -> str:
    """``sha256:<hex>`` of a file (maps, weights), streamed in 1 MiB blocks."""
    p = Path(path)
    h = hashlib.sha256()
    try:
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(2**20), b""):
                h.update(block)
    except OSError as exc:
        raise LogError(f"{p}: cannot checksum: {exc.strerror}") from exc
    return "sha256:" + h.hexdigest()
