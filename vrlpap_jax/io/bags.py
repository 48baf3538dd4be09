"""ROS bags in: camera frames and odometry from ROS 1 and ROS 2 bags to demos, with no ROS install.

Reads through the `rosbags` library:
- ROS 1: one or more `.bag` files (split recordings of one session are merged in time);
- ROS 2: a bag directory (metadata.yaml + `.db3` or `.mcap` files), one of its storage files, or
  a lone `.mcap`/`.db3` file without metadata.yaml.

Messages: camera frames as sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8, mono16, bayer_*8,
yuv422/uyvy, yuv422_yuy2) or sensor_msgs/CompressedImage (JPEG, PNG); poses as nav_msgs/Odometry,
geometry_msgs/PoseStamped, PoseWithCovarianceStamped, or one parent -> child transform of /tf
(tf2_msgs/TFMessage; x, y and yaw are kept; z, roll and pitch are dropped); the camera from
sensor_msgs/CameraInfo (intrinsics only, see calibration.py).

Import (`import_bag`): frames are stamped by their header stamps (time_source="header"; zero
stamps fall back to the bag's receive time) or the bag's receive times (time_source="bag", for
recordings whose camera and odometry clocks disagree). Poses are interpolated to each frame's
stamp along the SE(2) geodesic (vrlpap_jax.io.align), never extrapolated; frames without a pose
are dropped. The frames are cut into demos at gaps, frames without poses and stops
(`SplitConfig`), and each demo is written in the project's format (vrlpap_jax.io.demo). JPEG and
PNG bytes of CompressedImage frames are stored as they are, without re-encoding; raw Images are
stored as PNG. Frames that do not decode, or whose size is not the calibration's, are skipped and
counted. The bag is read twice (stamps, then frames) so memory stays at one demo's frames.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import os
import struct
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np

from vrlpap_jax.camera import Calibration
from vrlpap_jax.errors import VrlpapError
from vrlpap_jax.io.align import SplitConfig, interpolate_poses, rate_limit, split_segments, yaw_from_quaternion
from vrlpap_jax.validate import at_least, checked, one_of

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
CAMERA_INFO_TYPES = ("sensor_msgs/msg/CameraInfo",)
MAX_FILE_GAP_S = 60.0  # split files of one ROS 1 session follow each other; a longer gap means other sessions
TF_TYPE = "tf2_msgs/msg/TFMessage"  # /tf: poses of one parent -> child frame pair (tf_frames)
POSE_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped",
              TF_TYPE)
ROS2_STORAGE_SUFFIXES = (".db3", ".mcap")


class BagError(VrlpapError):
    """A bag that cannot be read, or that lacks what was asked of it."""


class FrameError(Exception):
    """One camera frame that cannot be used (skipped and counted, not fatal)."""


@checked(at_least(0.0, "max_rate_hz"),
         one_of(("header", "bag"), "time_source"))
@dataclasses.dataclass(frozen=True)
class BagImportConfig:
    """Settings of `vrlpap import-bag` (the command-line options override them)."""

    max_rate_hz: float = 10.0  # keep at most this many frames per second (0: all)
    time_source: str = "header"  # "header": message header stamps; "bag": the bag's receive times
    split: SplitConfig = SplitConfig()  # where recordings are cut into demos (vrlpap_jax/io/align.py)


# --------------------------------------------------------------------------- opening bags


def bag_groups(paths: Sequence[str | os.PathLike]) -> list[list[Path]]:
    """Groups of paths that rosbags opens together: all ROS 1 files as one group (a session split
    into several files), each ROS 2 bag alone. A ROS 2 storage file (.db3, .mcap) stands for its
    bag directory when it has one (metadata.yaml beside it), else for itself."""
    ros1, ros2 = [], []
    for p in map(Path, paths):
        if not p.exists():
            raise BagError(f"{p}: no such bag file or directory")
        if p.is_file() and p.suffix == ".bag":
            ros1.append(p)
        elif p.is_dir() and (p / "metadata.yaml").is_file():
            ros2.append(p)
        elif p.is_file() and p.suffix in ROS2_STORAGE_SUFFIXES:
            # In its bag directory the file stands for the directory (which may hold split files);
            # alone (e.g. an .mcap from another recorder) rosbags reads the file itself.
            home = p.parent if (p.parent / "metadata.yaml").is_file() else p
            if home not in ros2:
                ros2.append(home)
        elif p.is_dir():
            raise BagError(f"{p}: a directory without metadata.yaml is not a ROS 2 bag")
        else:
            raise BagError(f"{p}: not a bag (expected a ROS 1 .bag file, or a ROS 2 bag directory "
                           "with metadata.yaml and .db3/.mcap files)")
    return ([ros1] if ros1 else []) + [[p] for p in ros2]


@contextlib.contextmanager
def open_bag(paths: Sequence[Path]) -> Iterator:
    """A rosbags AnyReader over one group of `bag_groups`, with errors that name the bag."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    paths = [Path(p) for p in paths]
    names = ", ".join(map(str, paths))
    is2 = any(p.suffix != ".bag" for p in paths)
    store = get_typestore(Stores.ROS2_HUMBLE if is2 else Stores.ROS1_NOETIC)
    try:
        reader = AnyReader(paths, default_typestore=store)
        reader.open()
    except (AnyReaderError, OSError, ValueError, KeyError, struct.error) as e:
        detail = " ".join(str(a) for a in e.args) or type(e).__name__
        hint = ""
        if _looks_truncated(detail):
            hint = (" The bag looks truncated or damaged: a recording cut off before it was closed has no "
                    "index; `vrlpap bag-reindex FILE --out NEW` keeps what is there (ROS 1 .bag, ROS 2 .mcap).")
        raise BagError(f"{names}: cannot read the bag ({detail}).{hint}") from None
    try:
        yield reader
    finally:
        reader.close()


def _looks_truncated(detail: str) -> bool:
    words = ("index", "truncat", "Got only", "could not be read", "damaged", "malformed", "not a database",
             "magic", "unexpected end", "Could not read", "empty")
    return any(w.lower() in detail.lower() for w in words)


def _read_all(reader, connections, what: str) -> Iterator[tuple]:
    """reader.messages with rosbags' mid-read errors (a damaged chunk) turned into a BagError."""
    try:
        yield from reader.messages(connections=connections)
    except Exception as e:
        if isinstance(e, VrlpapError):
            raise
        raise BagError(f"{', '.join(map(str, reader.paths))}: reading {what} failed ({type(e).__name__}: {e}). "
                       "The bag looks truncated or damaged.") from None


# --------------------------------------------------------------------------- bag-info


@dataclasses.dataclass(frozen=True)
class TopicSummary:
    name: str
    msgtype: str
    count: int
    detail: str = ""  # from its first message: image size and encoding, camera_info model, pose frames


@dataclasses.dataclass(frozen=True)
class BagSummary:
    """What `vrlpap bag-info` reports; `ready` says whether a demo can be imported from it."""

    paths: tuple[str, ...]
    ros_version: int
    start_s: float
    end_s: float
    message_count: int
    topics: tuple[TopicSummary, ...]
    file_spans: tuple[tuple[str, float, float], ...] = ()  # (path, start_s, end_s) of each ROS 1 file

    @property
    def duration_s(self) -> float:
        return max(self.end_s - self.start_s, 0.0)

    def file_gaps(self) -> list[str]:
        """Gaps longer than MAX_FILE_GAP_S between the files of one ROS 1 recording: files that far
        apart are not one session, and their images and poses would never line up."""
        spans = sorted(self.file_spans, key=lambda s: s[1])
        end, gaps = None, []
        for i, (path, start, stop) in enumerate(spans):
            if end is not None and start - end > MAX_FILE_GAP_S:
                gaps.append(f"{spans[i - 1][0]} ends {_span(start - end)} before {path} starts")
            end = stop if end is None else max(end, stop)
        return gaps

    def of_types(self, types: Sequence[str]) -> list[TopicSummary]:
        return [t for t in self.topics if t.msgtype in types and t.count > 0]

    @property
    def ready(self) -> bool:
        return bool(self.of_types(IMAGE_TYPES)) and bool(self.of_types(POSE_TYPES)) and not self.file_gaps()

    def verdict(self) -> str:
        images, poses = self.of_types(IMAGE_TYPES), self.of_types(POSE_TYPES)
        infos = self.of_types(CAMERA_INFO_TYPES)
        missing = []
        if not images:
            missing.append("a camera image topic (sensor_msgs/Image or sensor_msgs/CompressedImage)")
        if not poses:
            missing.append("a pose topic (nav_msgs/Odometry, geometry_msgs/PoseStamped, "
                           "PoseWithCovarianceStamped, or /tf)")
        parts = [f"images: {', '.join(t.name for t in images) or 'none'}",
                 f"poses: {', '.join(t.name for t in poses) or 'none'}",
                 f"camera_info: {', '.join(t.name for t in infos) or 'none (pass --calibration FILE)'}"]
        problems = ["it lacks " + " and ".join(missing)] if missing else []
        gaps = self.file_gaps()
        if gaps:
            problems.append(f"its files are not one recording ({'; '.join(gaps)}): pass the files of one session")
        head = "yes" if not problems else "no, " + "; ".join(problems)
        return f"holds what a demo needs: {head}\n  " + "\n  ".join(parts)


def bag_info(paths: Sequence[str | os.PathLike]) -> BagSummary:
    """Topics, types, counts and time span of one bag (or one group of split ROS 1 files)."""
    groups = bag_groups(paths)
    if len(groups) != 1:
        raise BagError("bag-info: pass one ROS 2 bag, or the .bag files of one ROS 1 recording")
    with open_bag(groups[0]) as reader:
        counts: dict[tuple[str, str], int] = {}
        for c in reader.connections:
            key = (c.topic, c.msgtype)
            counts[key] = counts.get(key, 0) + int(c.msgcount)
        topics = tuple(TopicSummary(n, t, k, _first_message_detail(reader, n, t) if k else "")
                       for (n, t), k in sorted(counts.items()))
        count = int(reader.message_count)
        start, end = (reader.start_time * 1e-9, reader.end_time * 1e-9) if count else (0.0, 0.0)
        is2 = reader.is2
    spans = () if is2 or len(groups[0]) < 2 else tuple(_file_span(p) for p in groups[0])
    return BagSummary(paths=tuple(map(str, groups[0])), ros_version=2 if is2 else 1, start_s=float(start),
                      end_s=float(end), message_count=count, topics=topics, file_spans=spans)


def _file_span(path: Path) -> tuple[str, float, float]:
    with open_bag([path]) as reader:
        if not reader.message_count:
            return str(path), float("inf"), float("-inf")
        return str(path), reader.start_time * 1e-9, reader.end_time * 1e-9


def _span(seconds: float) -> str:
    for unit, size in (("days", 86400.0), ("h", 3600.0), ("min", 60.0)):
        if seconds >= size:
            return f"{seconds / size:.1f} {unit}"
    return f"{seconds:.1f} s"


def _first_message_detail(reader, topic: str, msgtype: str) -> str:
    """One line about the first message of an image, camera_info or pose topic ("" for others)."""
    if msgtype not in IMAGE_TYPES + CAMERA_INFO_TYPES + POSE_TYPES:
        return ""
    conns = [c for c in reader.connections if c.topic == topic and c.msgtype == msgtype]
    try:
        conn, _, raw = next(iter(reader.messages(connections=conns)))
        msg = reader.deserialize(raw, conn.msgtype)
        if msgtype == "sensor_msgs/msg/CompressedImage":
            try:
                rgb, _ = decode_frame(msg, msgtype)
                return f"{rgb.shape[1]}x{rgb.shape[0]} {msg.format}"
            except FrameError as e:
                return f"first frame unusable: {e}"
        if msgtype == "sensor_msgs/msg/Image":
            return f"{msg.width}x{msg.height} {msg.encoding}"
        if msgtype in CAMERA_INFO_TYPES:
            K = np.asarray(getattr(msg, "K", getattr(msg, "k", np.zeros(9))))
            state = "uncalibrated (K = 0)" if not np.any(K) else f"fx {K[0]:.1f}"
            return f"{msg.width}x{msg.height} {msg.distortion_model or 'no model'}, {state}"
        if msgtype == TF_TYPE:
            return "frames " + ", ".join(sorted({f"{a} -> {b}" for a, b in _tf_pairs(msg)}))
        child = getattr(msg, "child_frame_id", "")
        return f"frame {msg.header.frame_id or '?'}" + (f" -> {child}" if child else "")
    except Exception as e:  # a summary must not fail on one odd message
        return f"first message unreadable ({type(e).__name__})"


def format_bag_info(summary: BagSummary) -> str:
    """The human-readable bag-info report."""
    size = sum(_path_size(Path(p)) for p in summary.paths)
    lines = [f"bag: {', '.join(summary.paths)} (ROS {summary.ros_version}, {size / 1e6:.1f} MB)",
             f"start {summary.start_s:.3f} s ({_utc(summary.start_s)}), end {summary.end_s:.3f} s, "
             f"duration {summary.duration_s:.1f} s, {summary.message_count} messages"]
    width = max([len(t.name) for t in summary.topics] + [5])
    twidth = max([len(t.msgtype) for t in summary.topics] + [4])
    lines.append(f"{'topic':<{width}}  {'type':<{twidth}}  {'count':>7}  {'rate':>8}  first message")
    for t in summary.topics:
        rate = t.count / summary.duration_s if summary.duration_s > 0 else 0.0
        lines.append(f"{t.name:<{width}}  {t.msgtype:<{twidth}}  {t.count:>7}  {rate:>5.1f} Hz  {t.detail}".rstrip())
    lines.append(summary.verdict())
    return "\n".join(lines)


def _utc(seconds: float) -> str:
    if seconds < 1e8:  # simulated time, not a date
        return "sim time"
    return datetime.datetime.fromtimestamp(seconds, datetime.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def _path_size(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir() else p.stat().st_size


def describe_topics(reader) -> str:
    """'name (type, count)' for every topic of an open reader (for error messages)."""
    items = sorted({(c.topic, c.msgtype): 0 for c in reader.connections})
    counts = {k: sum(int(c.msgcount) for c in reader.connections if (c.topic, c.msgtype) == k) for k in items}
    return "; ".join(f"{n} ({t}, {counts[(n, t)]})" for n, t in items) or "none"


def find_connections(reader, topic: str, types: Sequence[str], role: str) -> list:
    """The reader's connections of `topic`, checked to be of one of `types`."""
    conns = [c for c in reader.connections if c.topic == topic]
    where = ", ".join(map(str, reader.paths))
    if not conns:
        raise BagError(f"{where}: no topic {topic} ({role}); the bag has: {describe_topics(reader)}")
    bad = sorted({c.msgtype for c in conns if c.msgtype not in types})
    if bad:
        raise BagError(f"{where}: topic {topic} is {', '.join(bad)}, but the {role} must be one of "
                       f"{', '.join(types)}")
    if not any(int(c.msgcount) for c in conns):
        raise BagError(f"{where}: topic {topic} ({role}) has no messages")
    return conns


# --------------------------------------------------------------------------- messages


def stamp_seconds(header) -> float:
    return float(header.stamp.sec) + 1e-9 * float(header.stamp.nanosec)


def raw_header_stamp(raw: bytes, is2: bool) -> float:
    """Header stamp of a serialised message whose first field is std_msgs/Header, without
    deserialising the rest (image payloads are large): ROS 1 puts seq then sec, nsec (uint32 LE);
    CDR puts a 4-byte encapsulation header, then sec (int32), nanosec (uint32) in its byte order."""
    if is2:
        if len(raw) < 12:
            raise FrameError("message too short for a header")
        order = "<" if raw[1] & 1 else ">"
        sec, nsec = struct.unpack_from(order + "iI", raw, 4)
    else:
        if len(raw) < 12:
            raise FrameError("message too short for a header")
        sec, nsec = struct.unpack_from("<II", raw, 4)
    return sec + 1e-9 * nsec


def pose_from_message(msg, msgtype: str) -> tuple[float, float, float, float]:
    """(stamp_s, x, y, yaw) of an Odometry, PoseStamped or PoseWithCovarianceStamped message."""
    pose = msg.pose if msgtype == "geometry_msgs/msg/PoseStamped" else msg.pose.pose
    q = pose.orientation
    return stamp_seconds(msg.header), float(pose.position.x), float(pose.position.y), float(
        yaw_from_quaternion(q.x, q.y, q.z, q.w))


def _magic_extension(data: bytes) -> str | None:
    if data[:3] == b"\xff\xd8\xff":
        return ".jpg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return ".png"
    return None


BAYER_CODES = {"bayer_rggb8": cv2.COLOR_BayerRGGB2RGB, "bayer_bggr8": cv2.COLOR_BayerBGGR2RGB,
               "bayer_gbrg8": cv2.COLOR_BayerGBRG2RGB, "bayer_grbg8": cv2.COLOR_BayerGRBG2RGB}


def _raw_image_rgb(msg) -> np.ndarray:  # noqa: C901  # one branch per ROS image encoding
    """(H, W, 3) uint8 RGB of a sensor_msgs/Image; raises FrameError for unsupported encodings."""
    enc, h, w, step = str(msg.encoding).lower(), int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3, "mono16": 2,
                "16uc1": 2, "yuv422": 2, "uyvy": 2, "yuv422_yuy2": 2, "yuyv": 2, **dict.fromkeys(BAYER_CODES, 1)}
    if enc not in channels:
        raise FrameError(f"encoding {msg.encoding!r} not supported")
    row_bytes = w * channels[enc]
    if h <= 0 or w <= 0 or step < row_bytes or data.size < step * h:
        raise FrameError(f"{w}x{h} {enc} image with step {step} holds only {data.size} bytes")
    rows = data[: step * h].reshape(h, step)[:, :row_bytes]
    if enc in ("mono16", "16uc1"):
        order = ">" if msg.is_bigendian else "<"
        grey16 = rows.copy().view(order + "u2").reshape(h, w)
        grey = (grey16 >> 8).astype(np.uint8)
        return np.repeat(grey[..., None], 3, -1)
    img = rows.reshape(h, w, channels[enc]) if channels[enc] > 1 else rows.reshape(h, w)
    if enc in ("rgb8", "8uc3"):
        return np.ascontiguousarray(img) if enc == "rgb8" else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if enc == "bgr8":
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if enc == "rgba8":
        return np.ascontiguousarray(img[..., :3])
    if enc == "bgra8":
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    if enc in ("mono8", "8uc1"):
        return np.repeat(img[..., None], 3, -1)
    if enc in BAYER_CODES:
        # OpenCV names Bayer patterns by the second row's first two pixels, ROS by the first row's.
        ros_to_cv = {"bayer_rggb8": cv2.COLOR_BayerBG2RGB, "bayer_bggr8": cv2.COLOR_BayerRG2RGB,
                     "bayer_gbrg8": cv2.COLOR_BayerGR2RGB, "bayer_grbg8": cv2.COLOR_BayerGB2RGB}
        return cv2.cvtColor(np.ascontiguousarray(img), ros_to_cv[enc])
    if enc in ("yuv422", "uyvy"):
        return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_YUV2RGB_UYVY)
    return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_YUV2RGB_YUY2)


def decode_frame(msg, msgtype: str) -> tuple[np.ndarray, tuple[bytes, str] | None]:
    """(H, W, 3) uint8 RGB of an image message, and its (bytes, extension) when it can be stored
    as it is (JPEG or PNG CompressedImage). Raises FrameError when it cannot be used."""
    if msgtype == "sensor_msgs/msg/CompressedImage":
        fmt = str(msg.format).lower()
        if "compresseddepth" in fmt:
            raise FrameError(f"compressedDepth frame ({msg.format!r}) is not a colour image")
        data = bytes(np.asarray(msg.data, dtype=np.uint8))
        if not data:
            raise FrameError("empty CompressedImage")
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise FrameError(f"CompressedImage ({msg.format!r}) does not decode")
        ext = _magic_extension(data)
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), ((data, ext) if ext else None)
    return _raw_image_rgb(msg), None


# --------------------------------------------------------------------------- calibration


def calibration_for_import(reader, image_topic: str, camera_info_topic: str | None, calibration: Calibration | None,
                           base_from_camera: np.ndarray | None, rectified: bool = False) -> tuple[Calibration, str]:
    """The demo's calibration and a note of where it came from.

    camera_info (given, or `<image topic's namespace>/camera_info` when no calibration is given)
    supplies the intrinsics, else the calibration file does; the extrinsics come from
    `base_from_camera` when given, else from the calibration file.
    """
    from vrlpap_jax.calibration import calibration_from_camera_info

    where = ", ".join(map(str, reader.paths))
    if camera_info_topic is None and calibration is None:
        sibling = image_topic.rsplit("/", 1)[0] + "/camera_info"
        if any(c.topic == sibling for c in reader.connections):
            camera_info_topic = sibling
        else:
            raise BagError(f"{where}: no calibration: pass --calibration FILE, or --camera-info-topic TOPIC with "
                           f"--mounting/--extrinsics (no {sibling} in the bag; it has: {describe_topics(reader)})")
    if camera_info_topic is None:
        if base_from_camera is not None:  # the file's intrinsics, the given camera pose
            return dataclasses.replace(calibration, base_from_camera=np.asarray(base_from_camera, float),
                                       ground_points=None, image_points=None), "calibration file + given extrinsics"
        return calibration, "calibration file"
    conns = find_connections(reader, camera_info_topic, CAMERA_INFO_TYPES, "camera_info topic")
    if base_from_camera is None and calibration is None:
        raise BagError(f"{where}: {camera_info_topic} gives the intrinsics, but camera_info carries no extrinsics: "
                       "pass --mounting height_m=H pitch_deg=P [roll_deg= yaw_deg= x_m= y_m=], --extrinsics FILE, "
                       "or --calibration FILE (its extrinsics are used)")
    for conn, _, raw in _read_all(reader, conns, camera_info_topic):
        msg = reader.deserialize(raw, conn.msgtype)
        pose, ground, image = base_from_camera, None, None
        source = f"{camera_info_topic} + given extrinsics"
        if pose is None:
            # The file's camera pose; or its point pairs, which are raw pixels of its image size.
            pose, source = calibration.base_from_camera, f"{camera_info_topic} + extrinsics of the calibration file"
            if pose is None:
                if (calibration.width, calibration.height) != (int(msg.width), int(msg.height)):
                    raise BagError(f"{where}: the calibration file's ground/image point pairs are for "
                                   f"{calibration.width}x{calibration.height} images, but {camera_info_topic} "
                                   f"says {msg.width}x{msg.height}")
                ground, image = calibration.ground_points, calibration.image_points
        info = calibration_from_camera_info(msg, base_from_camera=pose, ground_points=ground, image_points=image,
                                            rectified=rectified, name=image_topic.strip("/").replace("/", "_"),
                                            where=f"{where}: {camera_info_topic}")
        return info, source
    raise BagError(f"{where}: {camera_info_topic} has no messages")


# --------------------------------------------------------------------------- import


@dataclasses.dataclass
class ImportReport:
    """What `import_bag` did: demos written and frames dropped, by reason."""

    demos: list[dict] = dataclasses.field(default_factory=list)
    overviews: list[str] = dataclasses.field(default_factory=list)  # pictures of the track and the demos
    frames_in_window: int = 0
    dropped: dict[str, int] = dataclasses.field(default_factory=dict)
    calibration_source: str = ""

    def count(self, reason: str, n: int = 1) -> None:
        if n:
            self.dropped[reason] = self.dropped.get(reason, 0) + int(n)

    def summary(self) -> str:
        frames = sum(d["num_frames"] for d in self.demos)
        lines = [f"wrote {len(self.demos)} demo(s), {frames} frames of {self.frames_in_window} in the time window"]
        for d in self.demos:
            lines.append(f"  {d['path']}: {d['num_frames']} frames, {d['duration_s']:.1f} s, {d['length_m']:.1f} m "
                         f"(after: {d['reason']})")
        if self.dropped:
            lines.append("dropped frames: " + ", ".join(f"{k}: {v}" for k, v in sorted(self.dropped.items())))
        lines.append(f"calibration: {self.calibration_source}")
        lines.extend(f"overview: {p}" for p in self.overviews)
        return "\n".join(lines)


def _tf_pairs(msg) -> Iterator[tuple[str, str]]:
    for tf in msg.transforms:
        yield tf.header.frame_id.strip("/"), tf.child_frame_id.strip("/")


def _tf_poses(msg, frames: tuple[str, str]) -> Iterator[tuple[float, float, float, float]]:
    """(stamp_s, x, y, yaw) of each transform parent -> child in a tf2_msgs/TFMessage."""
    for tf, pair in zip(msg.transforms, _tf_pairs(msg), strict=True):
        if pair == frames:
            t, q = tf.transform.translation, tf.transform.rotation
            yield stamp_seconds(tf.header), float(t.x), float(t.y), float(yaw_from_quaternion(q.x, q.y, q.z, q.w))


def _read_poses(reader, conns, time_source: str, topic: str,
                tf_frames: tuple[str, str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    rows = []
    pairs: dict[tuple[str, str], int] = {}
    frames = None if tf_frames is None else (tf_frames[0].strip("/"), tf_frames[1].strip("/"))
    for conn, t_ns, raw in _read_all(reader, conns, topic):
        msg = reader.deserialize(raw, conn.msgtype)
        if conn.msgtype == TF_TYPE:
            for pair in _tf_pairs(msg):
                pairs[pair] = pairs.get(pair, 0) + 1
            found = list(_tf_poses(msg, frames)) if frames else []
        else:
            found = [pose_from_message(msg, conn.msgtype)]
        for stamp, x, y, yaw in found:
            rows.append((t_ns * 1e-9 if time_source == "bag" or stamp == 0 else stamp, x, y, yaw))
    if pairs and not rows:
        listed = ", ".join(f"{a} -> {b} ({n})" for (a, b), n in sorted(pairs.items()))
        need = (f"no transform {frames[0]} -> {frames[1]}" if frames else
                "a /tf pose topic needs the frame pair: pass --tf-frames PARENT CHILD (e.g. odom base_link)")
        raise BagError(f"{', '.join(map(str, reader.paths))}: {topic}: {need}; its transforms: {listed}")
    a = np.asarray(rows, dtype=np.float64).reshape(-1, 4)
    a = a[np.all(np.isfinite(a), axis=1)]
    a = a[np.argsort(a[:, 0], kind="stable")]
    # Duplicate stamps: keep the last pose of each (a re-published or corrected message).
    keep = np.append(np.diff(a[:, 0]) > 0, True) if len(a) else np.zeros(0, bool)
    return a[keep, 0], a[keep, 1:]


def read_poses(paths: Sequence[str | os.PathLike], topic: str, time_source: str = "header",
               tf_frames: tuple[str, str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """All poses of `topic` in one bag: stamps (N,) seconds, strictly increasing, and (N, 3)
    (x, y, yaw) in the topic's frame (the odometry frame for nav_msgs/Odometry). For a /tf topic,
    `tf_frames` = (parent, child) picks the transform (a direct one: chains are not composed)."""
    groups = bag_groups(paths)
    if len(groups) != 1:
        raise BagError("read_poses: pass one ROS 2 bag, or the .bag files of one ROS 1 recording")
    with open_bag(groups[0]) as reader:
        return _read_poses(reader, find_connections(reader, topic, POSE_TYPES, "pose topic"), time_source, topic,
                           tf_frames)


def first_frame_size(paths: Sequence[str | os.PathLike], image_topic: str) -> tuple[int, int]:
    """(width, height) of the first decodable frame of `image_topic` in the first bag of `paths`
    (for calibration files that carry no image size, like the original runtime's)."""
    with open_bag(bag_groups(paths)[0]) as reader:
        conns = find_connections(reader, image_topic, IMAGE_TYPES, "image topic")
        for conn, _, raw in _read_all(reader, conns, image_topic):
            try:
                rgb, _ = decode_frame(reader.deserialize(raw, conn.msgtype), conn.msgtype)
            except Exception:  # an undecodable frame: try the next one
                continue
            return int(rgb.shape[1]), int(rgb.shape[0])
    raise BagError(f"{paths[0]}: no frame of {image_topic} decodes")


def _read_image_stamps(reader, conns, time_source: str, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """(bag times (M,), stamps (M,)) of the image messages, in bag order."""
    bag_t, stamps = [], []
    for _, t_ns, raw in _read_all(reader, conns, topic):
        try:
            stamp = raw_header_stamp(raw, reader.is2)
        except FrameError:
            stamp = np.nan
        bag_t.append(t_ns * 1e-9)
        stamps.append(t_ns * 1e-9 if time_source == "bag" or stamp == 0 else stamp)
    return np.asarray(bag_t, np.float64), np.asarray(stamps, np.float64)


def import_bag(paths: Sequence[str | os.PathLike], out_dir: str | os.PathLike, image_topic: str, pose_topic: str,
               camera_info_topic: str | None = None, calibration: Calibration | None = None,
               base_from_camera: np.ndarray | None = None, start_s: float | None = None, end_s: float | None = None,
               config: BagImportConfig = BagImportConfig(), rectified: bool = False, name: str | None = None,
               overwrite: bool = False, progress: Callable[[int, int], None] | None = None,
               tf_frames: tuple[str, str] | None = None) -> ImportReport:
    """Imports one bag (or one group of split ROS 1 files; several bags are imported in turn) into
    demos under `out_dir` named `<name>_<k>` (name: the first bag's stem).

    start_s / end_s: the time window, seconds after the bag's first message (like rosbag play -s/-u).
    tf_frames: (parent, child), e.g. ("odom", "base_link"), when pose_topic is /tf.
    Raises BagError for missing topics or a bag that cannot be read; see the module docstring.
    """
    if config.time_source not in ("header", "bag"):
        raise BagError(f"time_source must be 'header' or 'bag', got {config.time_source!r}")
    report = ImportReport()
    out_dir = Path(out_dir)
    for g, group in enumerate(bag_groups(paths)):
        base = name or group[0].stem
        _import_group(group, out_dir, f"{base}_{g}" if len(bag_groups(paths)) > 1 and name else base,
                      image_topic, pose_topic, camera_info_topic, calibration, base_from_camera, start_s, end_s,
                      config, rectified, overwrite, progress, report, tf_frames)
    return report


# The import of one bag group, step by step, each step naming what it refuses.
def _import_group(group, out_dir, base, image_topic, pose_topic, camera_info_topic, calibration, base_from_camera,  # noqa: C901, PLR0915
                  start_s, end_s, config, rectified, overwrite, progress, report, tf_frames) -> None:
    from vrlpap_jax.io.demo import write_demo
    from vrlpap_jax.io.images import encode_image

    with open_bag(group) as reader:
        where = ", ".join(map(str, group))
        image_conns = find_connections(reader, image_topic, IMAGE_TYPES, "image topic")
        pose_conns = find_connections(reader, pose_topic, POSE_TYPES, "pose topic")
        cal, report.calibration_source = calibration_for_import(reader, image_topic, camera_info_topic, calibration,
                                                                base_from_camera, rectified)
        pose_t, poses = _read_poses(reader, pose_conns, config.time_source, pose_topic, tf_frames)
        if len(pose_t) < 2:
            raise BagError(f"{where}: {pose_topic} has {len(pose_t)} usable pose(s); at least 2 are needed")
        bag_t, stamps = _read_image_stamps(reader, image_conns, config.time_source, image_topic)
        bag_start = reader.start_time * 1e-9
        in_window = np.isfinite(stamps)
        if start_s is not None:
            in_window &= bag_t >= bag_start + start_s
        if end_s is not None:
            in_window &= bag_t <= bag_start + end_s
        report.frames_in_window += int(in_window.sum())
        report.count("unreadable header", int(np.sum(~np.isfinite(stamps))))
        # Frames in stamp order, one per stamp, no denser than max_rate_hz.
        cand = np.flatnonzero(in_window)
        cand = cand[np.argsort(stamps[cand], kind="stable")]
        if len(cand):
            unique = np.append(True, np.diff(stamps[cand]) > 0)
            report.count("duplicate stamp", int(np.sum(~unique)))
            cand = cand[unique]
        kept = cand[rate_limit(stamps[cand], config.max_rate_hz)]
        report.count("rate limit", len(cand) - len(kept))
        frame_poses, valid = interpolate_poses(pose_t, poses, stamps[kept], config.split.max_pose_gap_s,
                                               config.split.max_pose_speed_mps)
        if len(kept) and not valid.any():
            raise BagError(
                f"{where}: no frame of {image_topic} falls within the poses of {pose_topic}: frames span "
                f"{stamps[kept].min():.3f}..{stamps[kept].max():.3f} s, poses {pose_t[0]:.3f}..{pose_t[-1]:.3f} s "
                f"(time source: {config.time_source}; if the camera and odometry clocks differ, try --time-source bag)")
        segments, dropped = split_segments(stamps[kept], frame_poses, valid, config.split)
        for k, v in dropped.items():
            report.count(k, v)
        # Pass 2: decode the chosen frames, one demo at a time.
        owner = {}  # message index -> (segment number, position in the segment)
        for s, seg in enumerate(segments):
            for pos, idx in enumerate(seg.indices):
                owner[int(kept[idx])] = (s, pos)
        pending: dict[int, list] = {s: [] for s in range(len(segments))}
        remaining = {s: len(seg.indices) for s, seg in enumerate(segments)}
        total, done, last_report = len(owner), 0, time.monotonic()
        sizes_seen: dict[tuple[int, int], int] = {}
        for m, (conn, _, raw) in enumerate(_read_all(reader, image_conns, image_topic)):
            if m not in owner:
                continue
            s, pos = owner[m]
            try:
                msg = reader.deserialize(raw, conn.msgtype)
                rgb, encoded = decode_frame(msg, conn.msgtype)
                if rgb.shape[:2] != (cal.height, cal.width):
                    sizes_seen[rgb.shape[1::-1]] = sizes_seen.get(rgb.shape[1::-1], 0) + 1
                    raise FrameError(f"frame is {rgb.shape[1]}x{rgb.shape[0]}, "
                                     f"the calibration {cal.width}x{cal.height}")
                first_ext = pending[s][0][2][1] if pending[s] else None
                if encoded is None or (first_ext is not None and encoded[1] != first_ext):
                    ext = first_ext or ".png"
                    encoded = (encode_image(rgb, ext), ext)
                pending[s].append((pos, segments[s].indices[pos], encoded))
            except FrameError as e:
                report.count("wrong size" if "calibration" in str(e) else "undecodable")
            except Exception:  # a message rosbags cannot deserialise: skipped and counted like the rest
                report.count("undecodable")
            remaining[s] -= 1
            done += 1
            if progress and (time.monotonic() - last_report > 2.0 or done == total):
                progress(done, total)
                last_report = time.monotonic()
            if remaining[s] == 0:
                _write_segment(out_dir, base, s, segments[s], pending.pop(s), stamps[kept], frame_poses, cal, group,
                               image_topic, pose_topic, camera_info_topic, config, overwrite, report, write_demo)
        if sizes_seen and not report.demos:
            sizes = ", ".join(f"{w}x{h} ({n})" for (w, h), n in sizes_seen.items())
            raise BagError(f"{where}: the frames of {image_topic} are {sizes}, but the calibration "
                           f"({report.calibration_source}) is for {cal.width}x{cal.height} images")
        written = [d for d in report.demos if Path(d["path"]).name.startswith(base + "_")]
        if written:
            report.overviews.append(str(plot_import_overview(
                out_dir / f"{base}_overview.png", poses, [load_poses_of(d["path"]) for d in written],
                [Path(d["path"]).name for d in written], title=f"{where}: {pose_topic}")))


def load_poses_of(demo_path: str | os.PathLike) -> np.ndarray:
    with np.load(Path(demo_path) / "poses.npz", allow_pickle=False) as f:
        return f["odom_poses"]


def plot_import_overview(path: Path, all_poses: np.ndarray, demo_poses: Sequence[np.ndarray],
                         names: Sequence[str], title: str = "") -> Path:
    """A picture of the whole pose track (grey) with each imported demo drawn over it in colour:
    where the recording was cut and what was dropped, at a glance."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vrlpap_jax.io.atomic import atomic_write_bytes

    fig, ax = plt.subplots(figsize=(6, 6), dpi=100)
    ax.plot(all_poses[:, 0], all_poses[:, 1], color="0.75", lw=3, label="odometry (grey: in no demo)")
    for k, (p, n) in enumerate(zip(demo_poses, names, strict=True)):
        ax.plot(p[:, 0], p[:, 1], lw=1.5, color=f"C{k % 10}", label=f"{n} ({len(p)} frames)")
        ax.plot(p[0, 0], p[0, 1], "o", color=f"C{k % 10}", ms=5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, odometry)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=8)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def _write_segment(out_dir, base, s, segment, frames, stamps, frame_poses, cal, group, image_topic, pose_topic,
                   camera_info_topic, config, overwrite, report, write_demo) -> None:
    frames.sort(key=lambda f: f[0])
    if len(frames) < config.split.min_frames:
        report.count("short piece", len(frames))
        return
    idx = np.asarray([f[1] for f in frames], dtype=int)
    number = len(report.demos)
    path = out_dir / f"{base}_{number:03d}"
    if path.exists() and not overwrite:
        raise BagError(f"{path}: already exists (pass --overwrite to replace it)")
    t, p = stamps[idx], frame_poses[idx]
    steps = np.diff(p[:, :2], axis=0)
    length = float(np.sum(np.hypot(steps[:, 0], steps[:, 1])))
    provenance = {"source": "rosbag", "bags": [str(g) for g in group], "image_topic": image_topic,
                  "pose_topic": pose_topic, "camera_info_topic": camera_info_topic,
                  "time_source": config.time_source, "max_rate_hz": config.max_rate_hz,
                  "start_stamp_s": float(t[0]), "end_stamp_s": float(t[-1]), "after": segment.reason,
                  "calibration_source": report.calibration_source,
                  "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")}
    write_demo(path, None, t, p, cal, provenance=provenance, encoded_frames=[f[2] for f in frames],
               overwrite=overwrite)
    report.demos.append({"path": str(path), "num_frames": len(idx), "duration_s": float(t[-1] - t[0]),
                         "length_m": length, "reason": segment.reason})
