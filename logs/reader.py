"""Read an orthonav MCAP recording back into the exact nav.messages objects.

The file is read front to back as a stream (not through its summary), so the same code reads
a finished recording and one whose writer crashed or was killed: every chunk that is complete
and passes its CRC is used, in the order it was written. A file that ends early or is corrupt
raises `LogError` naming the file and the byte offset, unless `recover=True`, which returns
what was readable with `Flight.truncated` set and a `TruncatedLogWarning`.
"""

from __future__ import annotations

import json
import struct
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zstandard
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from orthonav.logs import schemas as s
from orthonav.nav import messages as m
from orthonav.nav.errors import LogError
from orthonav.nav.geo import LocalFrame

# What a torn or damaged file raises inside the mcap stream reader.
_DAMAGE = (McapError, struct.error, EOFError, ValueError, zstandard.ZstdError, UnicodeDecodeError,
           KeyError, IndexError, MemoryError, RuntimeError)


class TruncatedLogWarning(UserWarning):
    """A recording ended early or was damaged; only its readable prefix was returned."""


@dataclass
class Flight:
    """A recorded run: the nav messages per type (in recorded order), the run's records, and
    `timeline`, every message in the order it was written (the order a replay feeds them)."""

    path: Path
    frame: LocalFrame
    metadata: dict[str, dict]
    imu: list[m.ImuSample] = field(default_factory=list)
    gps: list[m.GpsFix] = field(default_factory=list)
    baro: list[m.BaroSample] = field(default_factory=list)
    heading: list[m.HeadingSample] = field(default_factory=list)
    camera: list[m.CameraFrame] = field(default_factory=list)
    fixes: list[m.AbsoluteFix] = field(default_factory=list)
    estimates: list[m.NavEstimate] = field(default_factory=list)
    truth: list[m.TruthState] = field(default_factory=list)
    rejections: list[s.RejectionRecord] = field(default_factory=list)
    events: list[s.Event] = field(default_factory=list)
    statuses: list[s.StatusRecord] = field(default_factory=list)
    autopilot: list[s.AutopilotMessage] = field(default_factory=list)  # an autopilot in the loop's own reports
    timeline: list[Any] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    truncated: bool = False
    problem: str | None = None
    lossy_images: bool = False
    dropped_frames: int = 0

    @property
    def run(self) -> dict:
        """The metadata the run was recorded with (scenario, seeds, checksums, provenance)."""
        return self.metadata.get("run", {})

    def measurements(self) -> Iterator[Any]:
        """What an estimator consumes, in recorded order (truth and estimates left out)."""
        kinds = (m.ImuSample, m.GpsFix, m.BaroSample, m.HeadingSample, m.CameraFrame, m.AbsoluteFix)
        return (msg for msg in self.timeline if isinstance(msg, kinds))


_LIST_OF = {
    m.ImuSample: "imu", m.GpsFix: "gps", m.BaroSample: "baro", m.HeadingSample: "heading",
    m.CameraFrame: "camera", m.AbsoluteFix: "fixes", m.NavEstimate: "estimates", m.TruthState: "truth",
    s.RejectionRecord: "rejections", s.Event: "events", s.StatusRecord: "statuses", s.AutopilotMessage: "autopilot",
}
_RECORD_TYPES = {**s.NAV_TYPES, **{name: cls for name, (cls, _) in s.LOG_RECORDS.items()}}


def read_flight(path: str | Path, recover: bool = False) -> Flight:
    """Read a recording made by `logs.recorder.Recorder`.

    Raises LogError for a missing file, a file that is not an orthonav MCAP, and (unless
    `recover`) one that is truncated or corrupt; that error's `partial` attribute holds the
    readable prefix as a Flight."""
    p = Path(path)
    if not p.is_file():
        raise LogError(f"{p}: no such recording")
    size = p.stat().st_size
    if size == 0:
        raise LogError(f"{p}: empty file, not an MCAP recording")
    state = _Decoder(p)
    problem = None
    with open(p, "rb") as f:
        records = StreamReader(f, validate_crcs=True, record_size_limit=size).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except _DAMAGE as exc:
                problem = f"truncated or corrupt at byte {f.tell()} of {size} ({type(exc).__name__}: {exc})"
                break
            state.handle(record)
    if not state.saw_header:
        raise LogError(f"{p}: not an MCAP file ({problem})")
    flight = state.finish()
    if problem is not None:
        n = len(flight.timeline)
        flight.truncated, flight.problem = True, problem
        if not recover:
            err = LogError(f"{p}: {problem}; {n} messages before that are readable with read_flight(..., recover=True)")
            err.partial = flight  # the readable prefix, for callers that want it anyway
            raise err
        warnings.warn(f"{p}: {problem}; returning the {n} messages before it", TruncatedLogWarning, stacklevel=2)
    return flight


class _Decoder:
    """Turns MCAP records into a Flight as they stream past."""

    def __init__(self, path: Path):
        self.path = path
        self.saw_header = False
        self.saw_footer = False
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.metadata: dict[str, dict] = {}
        self.images: dict[int, CompressedImage] = {}
        self.items: list[Any] = []
        self.counts: dict[str, int] = {}
        self.lossy = False
        self.dropped = 0

    def handle(self, record: Any) -> None:
        if isinstance(record, Header):
            self.saw_header = True
        elif isinstance(record, Schema):
            self.schemas[record.id] = record
        elif isinstance(record, Channel):
            self.channels[record.id] = record
        elif isinstance(record, Metadata):
            self.metadata[record.name] = self._metadata(record)
        elif isinstance(record, Message):
            self._message(record)
        elif isinstance(record, Footer):
            self.saw_footer = True

    def _metadata(self, record: Metadata) -> dict:
        if record.name == "orthonav":
            return dict(record.metadata)
        out = {}
        for key, text in record.metadata.items():
            try:
                out[key] = json.loads(text)
            except json.JSONDecodeError:
                out[key] = text  # written by another tool: keep the text
        return out

    def _message(self, msg: Message) -> None:
        channel = self.channels.get(msg.channel_id)
        if channel is None:
            raise LogError(f"{self.path}: message on unknown channel id {msg.channel_id} (file written out of order)")
        self.counts[channel.topic] = self.counts.get(channel.topic, 0) + 1
        schema = self.schemas.get(channel.schema_id)
        name = schema.name if schema is not None else ""
        where = f"{self.path}: {channel.topic} at log time {msg.log_time} ns"
        if channel.topic == s.TOPIC_CAMERA and name == "foxglove.CompressedImage":
            image = CompressedImage()
            try:
                image.ParseFromString(msg.data)
            except DecodeError as exc:
                raise LogError(f"{where}: bad CompressedImage: {exc}") from exc
            self.images[msg.sequence] = image
            return
        if not name.startswith(s.SCHEMA_PREFIX):
            return  # a display channel: derived data, not read back
        cls = _RECORD_TYPES.get(name[len(s.SCHEMA_PREFIX):])
        if cls is None:
            raise LogError(f"{where}: unknown orthonav schema {name!r} (written by a newer orthonav?)")
        try:
            record = json.loads(msg.data)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise LogError(f"{where}: bad JSON record: {exc}") from exc
        item = self._camera(record, where) if cls is m.CameraFrame else s.from_record(cls, record, where)
        if item is not None:
            self.items.append(item)

    def _camera(self, record: dict, where: str) -> m.CameraFrame | None:
        seq, fmt = record.pop("image_sequence"), record.pop("image_format")
        shape, mask = record.pop("shape"), record.pop("valid_png")
        image = self.images.pop(seq, None)
        if image is None:  # its image was in a chunk that did not survive
            self.dropped += 1
            return None
        self.lossy |= fmt != "png"
        pixels = s.decode_image(image.data, 1 if len(shape) == 2 else 3, where)
        if list(pixels.shape) != list(shape):
            raise LogError(f"{where}: camera image decodes to {pixels.shape}, record says {shape}")
        return s.from_record(m.CameraFrame, record, where, image=pixels, valid=s.decode_mask(mask, where))

    def finish(self) -> Flight:
        header = self.metadata.get("orthonav")
        if header is None or header.get("format") != s.FORMAT_NAME:
            raise LogError(f"{self.path}: not an orthonav recording (no 'orthonav' metadata record)")
        if header.get("format_version") != s.FORMAT_VERSION:
            raise LogError(f"{self.path}: recording format version {header.get('format_version')!r}, "
                           f"this orthonav reads {s.FORMAT_VERSION!r}")
        frame = s.frame_from_dict(json.loads(header["frame"]), f"{self.path}: metadata 'orthonav'.frame")
        flight = Flight(path=self.path, frame=frame, metadata=self.metadata, counts=self.counts,
                        lossy_images=self.lossy, dropped_frames=self.dropped)
        flight.timeline = self.items
        for item in self.items:
            getattr(flight, _LIST_OF[type(item)]).append(item)
        return flight
