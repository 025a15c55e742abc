"""How nav messages look inside an orthonav MCAP file, both ways.

Two kinds of channel, for two readers:

* **Lossless channels** (schema ``orthonav.<Type>``, JSON-schema + JSON), one per nav message
  type, from which `logs.reader` rebuilds the *exact* `nav.messages` objects. Floats are written
  with Python's ``repr`` (what `json.dumps` does), which round-trips every finite float64
  bit-exactly, so a replay sees the same numbers as the live run. JSON also keeps the channels
  plottable in Foxglove (``/nav/imu.specific_force[2]``). The pixels of a `CameraFrame` are not
  in JSON: they are the PNG in the paired ``foxglove.CompressedImage`` (lossless for uint8
  gray/RGB); the JSON side record carries the exact time, index and validity mask.
* **Display channels** in Foxglove's protobuf schemas (`foxglove.LocationFix`,
  `foxglove.PoseInFrame`, `foxglove.CompressedImage`), for Foxglove and rerun. They are derived
  views and are never read back.

Time: MCAP log time = ``start_ns + round(t * 1e9)`` ns, with t the message time in seconds since
the scenario start and ``start_ns`` the scenario's start as Unix time (a fixed, configurable date,
`record.start_utc`, so runs stay deterministic; Foxglove and rerun show real dates, not 1970).
The metadata ``orthonav.start_unix_ns`` holds it; the lossless channels carry t itself. A
``foxglove.FrameTransform`` on ``/tf`` places the ``ned`` frame of the poses in an ENU ``map``
frame, so PoseInFrame shows in Foxglove's 3D panel.
"""

from __future__ import annotations

import base64
import dataclasses
import datetime
import enum
import json
import math
import re
import typing
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp

from orthonav.nav import messages as m
from orthonav.nav.errors import LogError, MeasurementError
from orthonav.nav.geo import LocalFrame
from orthonav.nav.rotation import euler_from_quat

FORMAT_NAME = "orthonav-mcap"
FORMAT_VERSION = "1"
SCHEMA_PREFIX = "orthonav."

# Lossless channel topic per nav message type (the reader dispatches on the schema name,
# ``orthonav.<Type>``, not on the topic).
NAV_TYPES: dict[str, type] = {
    cls.__name__: cls
    for cls in (m.ImuSample, m.GpsFix, m.BaroSample, m.HeadingSample, m.CameraFrame,
                m.AbsoluteFix, m.NavEstimate, m.TruthState)
}
LOSSLESS_TOPICS = {
    "ImuSample": "/nav/imu",
    "GpsFix": "/nav/gps",
    "BaroSample": "/nav/baro",
    "HeadingSample": "/nav/heading",
    "CameraFrame": "/nav/camera_frame",
    "AbsoluteFix": "/nav/absolute_fix",
    "NavEstimate": "/nav/estimate",
    "TruthState": "/nav/truth",
}

# Display channels.
TOPIC_TRUTH_FIX, TOPIC_TRUTH_POSE = "/truth/fix", "/truth/pose"
TOPIC_GPS_FIX = "/gps/fix"
TOPIC_ESTIMATE_FIX, TOPIC_ESTIMATE_POSE = "/estimate/fix", "/estimate/pose"
TOPIC_CAMERA = "/camera/image"
TOPIC_OVERLAY = "/matcher/overlay"
TOPIC_REJECTIONS, TOPIC_STATUS, TOPIC_EVENTS = "/fix/rejections", "/estimator/status", "/events"
TOPIC_AUTOPILOT = "/autopilot/mavlink"  # what an autopilot in the loop (ArduPilot SITL) reported
POSE_FRAME_ID = "ned"  # the scenario's local NED frame (origin in the file metadata)
MAP_FRAME_ID = "map"  # ENU at the same origin, the parent of "ned" on /tf
TOPIC_TF = "/tf"
TOPIC_ERROR = "/estimate/error"  # display only: the estimate against the truth at each recorded epoch
DISPLAY_PREFIX = "orthonav_display."  # schemas of derived JSON channels (never read back)
ERROR_SCHEMA = {
    "title": DISPLAY_PREFIX + "EstimateError", "type": "object",
    "description": "The estimate's error against the truth (m) and its 3-sigma (largest horizontal axis)",
    "properties": {"t": {"type": "number"}, "horizontal_m": {"type": "number"}, "vertical_m": {"type": "number"},
                   "sigma3_h_m": {"type": "number"}},
}

# RGBA per display topic; rerun's verifier rejects LocationFix without a color.
COLORS = {
    "truth": (0.1, 0.8, 0.2, 1.0),
    "gps": (0.2, 0.4, 1.0, 1.0),
    "fix": (1.0, 0.6, 0.0, 1.0),
    "estimate": (0.9, 0.1, 0.1, 1.0),
}

# Array fields and their shapes (the JSON schema states them; the message classes enforce them).
_ARRAY_SHAPES: dict[str, dict[str, tuple[int, ...]]] = {
    "ImuSample": {"specific_force": (3,), "angular_rate": (3,)},
    "GpsFix": {"position_ned": (3,), "velocity_ned": (3,), "cov_position": (3, 3), "cov_velocity": (3, 3)},
    "AbsoluteFix": {"position_ned": (3,), "cov_position": (3, 3)},
    "NavEstimate": {"position_ned": (3,), "velocity_ned": (3,), "attitude": (4,), "accel_bias": (3,),
                    "gyro_bias": (3,), "covariance": (15, 15)},
    "TruthState": {"position_ned": (3,), "velocity_ned": (3,), "attitude": (4,), "angular_rate": (3,),
                   "specific_force": (3,)},
}
# CameraFrame fields that travel outside the generic JSON codec (pixels in the PNG, mask as PNG).
_CAMERA_SPECIAL = ("image", "valid")


# --------------------------------------------------------------------------- log records
@dataclass(frozen=True)
class RejectionRecord:
    """A fix (or measurement) the pipeline refused, with why.

    Recorded under the name `Rejection` (schema `orthonav.Rejection`, see `record_name`)."""

    t: float
    reason: str
    detail: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Event:
    """Something that happened during the run (GPS denied, fault injected, run failed, ...)."""

    t: float
    kind: str
    detail: dict = field(default_factory=dict)


@dataclass(frozen=True)
class StatusRecord:
    """An estimator health report (status healthy/degraded/failed and the reason)."""

    t: float
    status: str
    reason: str = ""
    detail: dict = field(default_factory=dict)


@dataclass(frozen=True)
class AutopilotMessage:
    """A MAVLink message from the autopilot in the loop, as it reported it: its type, the
    autopilot's boot time (s) and every field (pymavlink's names and units), at run time `t`."""

    t: float
    type: str
    boot_s: float
    fields: dict = field(default_factory=dict)


# The name each log record is recorded under (schema `orthonav.<name>`) -> its type and topic.
# The names are those of the recorded flights, whatever the Python classes are called now.
LOG_RECORDS: dict[str, tuple[type, str]] = {
    "Rejection": (RejectionRecord, TOPIC_REJECTIONS),
    "Event": (Event, TOPIC_EVENTS),
    "StatusRecord": (StatusRecord, TOPIC_STATUS),
    "AutopilotMessage": (AutopilotMessage, TOPIC_AUTOPILOT),
}
_LOG_RECORD_NAMES = {cls: name for name, (cls, _) in LOG_RECORDS.items()}


def record_name(cls: type) -> str:
    """The name a nav message or log record type is recorded under (its schema
    `orthonav.<name>`, the paths in record errors): a log record's LOG_RECORDS key, so that a
    renamed class (RejectionRecord, recorded as `Rejection`) still writes and reads the
    recorded flights; a nav message's class name."""
    return _LOG_RECORD_NAMES.get(cls, cls.__name__)


# --------------------------------------------------------------------------- time
DEFAULT_START_UTC = "2026-06-21T09:00:00Z"  # what t = 0 is when a run does not say


def utc_ns(text: str, what: str = "start_utc") -> int:
    """Unix time (ns) of an ISO 8601 date-time with a time zone ("2026-06-21T09:00:00Z")."""
    try:
        when = datetime.datetime.fromisoformat(str(text).replace("Z", "+00:00"))
    except ValueError:
        raise LogError(f"{what}: expected an ISO 8601 date-time like {DEFAULT_START_UTC!r}, got {text!r}") from None
    if when.tzinfo is None:
        raise LogError(f"{what}: {text!r} has no time zone; add Z (UTC) or an offset such as +02:00")
    delta = when - datetime.datetime(1970, 1, 1, tzinfo=datetime.UTC)
    return (delta.days * 86400 + delta.seconds) * 1_000_000_000 + delta.microseconds * 1000


def log_time_ns(t: float, what: str = "t", start_ns: int = 0) -> int:
    """MCAP log time of a message at scenario time `t` (s): start_ns + round(t * 1e9); t must be >= 0."""
    if not math.isfinite(t) or t < 0:
        raise LogError(f"{what}: log time must be a finite time >= 0 s since the scenario start, got {t}")
    return start_ns + int(round(t * 1e9))


def timestamp(t: float, start_ns: int = 0) -> Timestamp:
    ns = start_ns + int(round(t * 1e9))
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


# --------------------------------------------------------------------------- JSON codec
def jsonable(value: Any, where: str) -> Any:
    """`value` as plain JSON data (numpy -> lists/floats); non-finite floats raise LogError,
    because strict JSON has no NaN and a silent substitute would not be lossless."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    elif isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, enum.Enum):
        value = value.value
    if isinstance(value, bool) or value is None or isinstance(value, (str, int)):
        return value
    if isinstance(value, float):
        if not math.isfinite(value):
            raise LogError(f"{where}: cannot record the non-finite number {value} (strict JSON)")
        return value
    if isinstance(value, dict):
        return {str(k): jsonable(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v, f"{where}[{i}]") for i, v in enumerate(value)]
    raise LogError(f"{where}: cannot record a {type(value).__name__} (expected numbers, strings, lists, dicts)")


def dumps(record: dict, where: str) -> bytes:
    return json.dumps(jsonable(record, where), separators=(",", ":"), allow_nan=False).encode()


def to_record(msg: Any) -> dict:
    """Lossless JSON record of a nav message or log record (a CameraFrame without its pixels)."""
    name = record_name(type(msg))
    skip = _CAMERA_SPECIAL if name == "CameraFrame" else ()
    return {f.name: jsonable(getattr(msg, f.name), f"{name}.{f.name}")
            for f in dataclasses.fields(msg) if f.name not in skip}


def from_record(cls: type, record: dict, where: str, **extra: Any) -> Any:
    """Rebuild a message of type `cls` from its JSON record (plus fields given in `extra`)."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(record) - names
    if unknown:
        raise LogError(f"{where}: {record_name(cls)} record has unknown fields {sorted(unknown)} "
                       f"(written by a newer orthonav?)")
    try:
        return cls(**record, **extra)
    except (TypeError, ValueError, MeasurementError) as exc:
        raise LogError(f"{where}: cannot rebuild a {record_name(cls)}: {exc}") from exc


def _json_type(cls: type, name: str, hint: Any) -> dict:
    shape = _ARRAY_SHAPES.get(record_name(cls), {}).get(name)
    if shape is not None:
        item: dict = {"type": "number"}
        for n in reversed(shape):
            item = {"type": "array", "items": item, "minItems": n, "maxItems": n}
        return item
    if hint is float:
        return {"type": "number"}
    if hint is int:
        return {"type": "integer"}
    if hint is str:
        return {"type": "string"}
    if hint is dict:
        return {"type": "object"}
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        return {"type": "string", "enum": [e.value for e in hint]}
    return {}


def json_schema(cls: type, extra_properties: dict | None = None) -> bytes:
    """A JSON schema for the records of `cls` (Foxglove uses it to type the plot paths)."""
    hints = typing.get_type_hints(cls)
    skip = _CAMERA_SPECIAL if cls is m.CameraFrame else ()
    props = {f.name: _json_type(cls, f.name, hints.get(f.name)) for f in dataclasses.fields(cls) if f.name not in skip}
    props.update(extra_properties or {})
    schema = {"title": SCHEMA_PREFIX + record_name(cls), "type": "object", "properties": props,
              "description": (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else ""}
    return json.dumps(schema).encode()


# Extra JSON fields of the CameraFrame side record.
CAMERA_SIDE_FIELDS = {
    "image_sequence": {"type": "integer", "description": "MCAP sequence of the /camera/image message with the pixels"},
    "image_format": {"type": "string", "description": "png (lossless) or jpeg (lossy)"},
    "shape": {"type": "array", "items": {"type": "integer"}},
    "valid_png": {"type": ["string", "null"], "description": "validity mask as base64 PNG (0/255), or null"},
}


# --------------------------------------------------------------------------- images
IMAGE_FORMATS = ("png", "jpeg")


def encode_image(image: np.ndarray, fmt: str, jpeg_quality: int = 90) -> bytes:
    """PNG/JPEG bytes of an HxW or HxWx3 uint8 RGB image (PNG is lossless)."""
    if fmt not in IMAGE_FORMATS:
        raise LogError(f"image format: expected one of {IMAGE_FORMATS}, got {fmt!r}")
    img = np.ascontiguousarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
        raise LogError(f"image: expected HxW or HxWx3 uint8, got {img.dtype} {img.shape}")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if fmt == "jpeg" else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    ok, buf = cv2.imencode("." + ("jpg" if fmt == "jpeg" else "png"), img, params)
    if not ok:
        raise LogError(f"image: OpenCV could not encode a {img.shape} image as {fmt}")
    return buf.tobytes()


def decode_image(data: bytes, channels: int, where: str) -> np.ndarray:
    """HxW (channels=1) or HxWx3 RGB uint8 image from PNG/JPEG bytes."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE if channels == 1 else cv2.IMREAD_COLOR)
    if img is None:
        raise LogError(f"{where}: image data does not decode")
    return img if channels == 1 else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def encode_mask(valid: np.ndarray | None) -> str | None:
    if valid is None:
        return None
    return base64.b64encode(encode_image(np.asarray(valid, np.uint8) * np.uint8(255), "png")).decode("ascii")


def decode_mask(text: str | None, where: str) -> np.ndarray | None:
    if text is None:
        return None
    return decode_image(base64.b64decode(text), 1, where) > 127


# --------------------------------------------------------------------------- Foxglove views
_NED_TO_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def ned_to_enu_cov(cov_ned: np.ndarray) -> np.ndarray:
    """A 3x3 NED covariance in ENU axes (what LocationFix and NavSatFix expect)."""
    return _NED_TO_ENU @ np.asarray(cov_ned, np.float64) @ _NED_TO_ENU.T


def _color(kind: str) -> Color:
    r, g, b, a = COLORS[kind]
    return Color(r=r, g=g, b=b, a=a)


def location_fix(t: float, lat_lon_h: np.ndarray, cov_ned: np.ndarray, kind: str, frame_id: str,
                 velocity_ned: np.ndarray | None = None, yaw_rad: float | None = None, start_ns: int = 0) -> LocationFix:
    """LocationFix (altitude = height above the WGS84 ellipsoid, no geoid; covariance ENU,
    expressed in the local frame's axes, which differ from the tangent plane at the fix by
    the frame-to-fix angle, < 0.01 deg per km)."""
    msg = LocationFix(timestamp=timestamp(t, start_ns), frame_id=frame_id, latitude=float(lat_lon_h[0]),
                      longitude=float(lat_lon_h[1]), altitude=float(lat_lon_h[2]),
                      position_covariance=ned_to_enu_cov(cov_ned).ravel().tolist(),
                      position_covariance_type=LocationFix.PositionCovarianceType.KNOWN, color=_color(kind))
    if velocity_ned is not None:
        v = np.asarray(velocity_ned, np.float64)
        msg.velocity.CopyFrom(Vector3(x=float(v[1]), y=float(v[0]), z=float(-v[2])))
    if yaw_rad is not None:
        msg.heading = float(yaw_rad % (2 * math.pi))
    return msg


def yaw_of(quat: np.ndarray) -> float:
    return float(euler_from_quat(quat)[2])


def pose_in_frame(t: float, position_ned: np.ndarray, attitude: np.ndarray, start_ns: int = 0) -> PoseInFrame:
    """Pose of the body (FRD) in the local NED frame; quaternion body->NED."""
    p, q = np.asarray(position_ned, np.float64), np.asarray(attitude, np.float64)
    pose = Pose(position=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                orientation=Quaternion(x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0])))
    return PoseInFrame(timestamp=timestamp(t, start_ns), frame_id=POSE_FRAME_ID, pose=pose)


def map_to_ned(t: float, start_ns: int = 0) -> FrameTransform:
    """The ``ned`` frame in an ENU ``map`` frame at the same origin (x east, y north, z up: what
    Foxglove's 3D panel expects): a half turn about the (1, 1, 0) axis."""
    half = math.sqrt(0.5)
    return FrameTransform(timestamp=timestamp(t, start_ns), parent_frame_id=MAP_FRAME_ID, child_frame_id=POSE_FRAME_ID,
                          translation=Vector3(x=0.0, y=0.0, z=0.0), rotation=Quaternion(x=half, y=half, z=0.0, w=0.0))


def compressed_image(t: float, data: bytes, fmt: str, frame_id: str = "camera", start_ns: int = 0) -> CompressedImage:
    return CompressedImage(timestamp=timestamp(t, start_ns), frame_id=frame_id, data=data, format=fmt)


def fix_topic(source: str) -> str:
    """Display topic of the absolute fixes of one source (``/fix/matcher``, ``/fix/oracle``)."""
    clean = re.sub(r"[^A-Za-z0-9_]+", "_", source).strip("_") or "unknown"
    return f"/fix/{clean}"


def frame_to_dict(frame: LocalFrame) -> dict:
    return {"lat0_deg": frame.lat0_deg, "lon0_deg": frame.lon0_deg, "h0_m": frame.h0_m}


def frame_from_dict(d: dict, where: str) -> LocalFrame:
    try:
        return LocalFrame(float(d["lat0_deg"]), float(d["lon0_deg"]), float(d["h0_m"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise LogError(f"{where}: bad local frame record {d!r}: {exc}") from exc
