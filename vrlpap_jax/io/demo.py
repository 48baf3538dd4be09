"""The one on-disk demonstration format, for real (ROS bag) and simulated demos alike.

A demo is a directory:

    DEMO/
      demo.json          {"format": "vrlpap-demo", "version": 1, "name": ..., "num_frames": T,
                          "image_size": [width, height], "frame_pattern": "frames/{:06d}.png",
                          "provenance": {...free-form: source, world, seed, bag, created...}}
      calibration.yaml   the camera (ROS camera_info YAML with extrinsics, vrlpap_jax.calibration)
      poses.npz          timestamps_s: (T,) float64, strictly increasing, seconds
                         odom_poses:   (T, 3) float64, base pose (x, y, theta) in the odometry
                                       frame at each frame's timestamp (metres, radians)
      frames/000000.png  T image files (PNG or JPEG), RGB content, decoded lazily on demand
      ground_truth.npz   optional, EVALUATION ONLY (simulated demos): true_poses (T, 3) and any
                         other arrays (terrain labels, world id, costs). Training never reads it.

Demos are written atomically (to a temp directory, then renamed). A directory of demos is any
directory whose sub-directories hold demo.json files.
"""

from __future__ import annotations

import dataclasses
import json
import os
import zipfile
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from vrlpap_jax.calibration import load_calibration, save_calibration
from vrlpap_jax.camera import Calibration
from vrlpap_jax.errors import CalibrationError, DemoFormatError
from vrlpap_jax.io.atomic import atomic_directory

FORMAT = "vrlpap-demo"
VERSION = 1


class _Timeline:
    """What both kinds of demo derive from their timestamps."""

    timestamps_s: np.ndarray

    @property
    def num_frames(self) -> int:
        return len(self.timestamps_s)

    @property
    def duration_s(self) -> float:
        return float(self.timestamps_s[-1] - self.timestamps_s[0]) if self.num_frames else 0.0


@dataclasses.dataclass(frozen=True)
class Demo(_Timeline):
    """A demonstration opened from disk; frames are read lazily (`frame`, `frames`)."""

    path: Path
    name: str
    timestamps_s: np.ndarray  # (T,) float64
    odom_poses: np.ndarray  # (T, 3) float64
    calibration: Calibration
    frame_pattern: str
    image_size: tuple[int, int]  # (width, height)
    provenance: dict

    def frame_path(self, index: int) -> Path:
        return self.path / self.frame_pattern.format(int(index))

    def frame(self, index: int) -> np.ndarray:
        """(height, width, 3) uint8 RGB."""
        path = self.frame_path(index)
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise DemoFormatError(f"{path}: frame {index} is missing or not a decodable image")
        if bgr.shape[1::-1] != self.image_size:
            raise DemoFormatError(
                f"{path}: frame is {bgr.shape[1]}x{bgr.shape[0]}, demo.json image_size says "
                f"{self.image_size[0]}x{self.image_size[1]}"
            )
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def frames(self, indices: Sequence[int] | None = None) -> np.ndarray:
        """(len(indices), height, width, 3) uint8 RGB; all frames when indices is None."""
        indices = range(self.num_frames) if indices is None else indices
        return np.stack([self.frame(i) for i in indices]) if len(indices) else np.zeros(
            (0, self.image_size[1], self.image_size[0], 3), np.uint8)

    def ground_truth(self) -> dict[str, np.ndarray]:
        """Evaluation-only metadata of simulated demos ({} when there is none)."""
        path = self.path / "ground_truth.npz"
        if not path.exists():
            return {}
        try:
            with np.load(path, allow_pickle=False) as f:
                return {k: f[k] for k in f.files}
        except NPZ_ERRORS as e:
            _fail(path, f"damaged or not an .npz archive ({type(e).__name__}: {e})")


@dataclasses.dataclass(frozen=True)
class InMemoryDemo(_Timeline):
    """A demo held in memory (e.g. straight from the simulator, no disk round trip).

    Same interface as `Demo`: training code accepts either.
    """

    name: str
    frames_rgb: np.ndarray  # (T, height, width, 3) uint8
    timestamps_s: np.ndarray  # (T,) float64
    odom_poses: np.ndarray  # (T, 3) float64
    calibration: Calibration
    provenance: dict = dataclasses.field(default_factory=dict)
    ground_truth_arrays: dict = dataclasses.field(default_factory=dict)  # evaluation only

    def __post_init__(self):
        validate_poses(np.asarray(self.timestamps_s), np.asarray(self.odom_poses), f"in-memory demo {self.name}")
        if len(self.frames_rgb) != len(self.timestamps_s):
            raise DemoFormatError(f"in-memory demo {self.name}: {len(self.frames_rgb)} frames but "
                                  f"{len(self.timestamps_s)} timestamps/poses (they must match)")

    @property
    def image_size(self) -> tuple[int, int]:
        return (int(self.calibration.width), int(self.calibration.height))

    def frame(self, index: int) -> np.ndarray:
        return np.asarray(self.frames_rgb[index])

    def frames(self, indices: Sequence[int] | None = None) -> np.ndarray:
        return np.asarray(self.frames_rgb if indices is None else self.frames_rgb[np.asarray(indices, dtype=int)])

    def ground_truth(self) -> dict[str, np.ndarray]:
        return dict(self.ground_truth_arrays)


def _fail(path: Path, message: str):
    raise DemoFormatError(f"{path}: {' '.join(message.split())}")  # one line, whatever the cause said


# What np.load raises for a truncated, empty or foreign .npz (object arrays: ValueError).
NPZ_ERRORS = (zipfile.BadZipFile, EOFError, ValueError, OSError)


def validate_poses(timestamps_s: np.ndarray, odom_poses: np.ndarray, where: str) -> None:
    """Raises DemoFormatError unless timestamps (T,) increase strictly and poses (T, 3) are finite."""
    where = Path(where)
    if timestamps_s.ndim != 1:
        _fail(where, f"field timestamps_s must have shape (T,), got {timestamps_s.shape}")
    if odom_poses.shape != (len(timestamps_s), 3):
        _fail(where, f"field odom_poses must have shape (T, 3) = ({len(timestamps_s)}, 3), got {odom_poses.shape}")
    if not np.all(np.isfinite(timestamps_s)) or np.any(np.diff(timestamps_s) <= 0):
        _fail(where, "field timestamps_s must be finite and strictly increasing")
    bad = np.flatnonzero(~np.all(np.isfinite(odom_poses), axis=1))
    if bad.size:
        _fail(where, f"field odom_poses has non-finite values at frames {bad[:5].tolist()} "
                     "(expected finite x, y, theta)")


def write_demo(
    path: str | os.PathLike,
    frames: np.ndarray | Sequence[np.ndarray],
    timestamps_s: np.ndarray,
    odom_poses: np.ndarray,
    calibration: Calibration,
    provenance: dict | None = None,
    ground_truth: dict[str, np.ndarray] | None = None,
    encoded_frames: Sequence[tuple[bytes, str]] | None = None,
    overwrite: bool = False,
) -> Path:
    """Writes one demo atomically and returns its path.

    frames: (T, height, width, 3) uint8 RGB, encoded as PNG. Or pass `encoded_frames` instead:
    T (bytes, extension) pairs already encoded (e.g. JPEG bytes straight from a bag, no re-encode);
    then `frames` must be None.
    """
    path = Path(path)
    timestamps_s = np.asarray(timestamps_s, dtype=np.float64)
    odom_poses = np.asarray(odom_poses, dtype=np.float64)
    validate_poses(timestamps_s, odom_poses, str(path))
    count = len(encoded_frames) if encoded_frames is not None else len(frames)
    if count != len(timestamps_s):
        _fail(path, f"{count} frames but {len(timestamps_s)} timestamps/poses (they must match)")
    ext = ".png" if encoded_frames is None else encoded_frames[0][1] if count else ".png"
    pattern = "frames/{:06d}" + ext
    with atomic_directory(path, overwrite=overwrite) as tmp:
        (tmp / "frames").mkdir()
        for i in range(count):
            if encoded_frames is None:
                img = np.asarray(frames[i])
                if img.shape != (calibration.height, calibration.width, 3) or img.dtype != np.uint8:
                    _fail(path, f"frame {i} must be ({calibration.height}, {calibration.width}, 3) uint8 RGB "
                                f"to match the calibration, got {img.shape} {img.dtype}")
                _, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
                data = buf.tobytes()
            else:
                data, e = encoded_frames[i]
                if e != ext:
                    _fail(path, f"encoded frame {i} has extension {e}, the first had {ext}")
            (tmp / pattern.format(i)).write_bytes(data)
        np.savez(tmp / "poses.npz", timestamps_s=timestamps_s, odom_poses=odom_poses)
        if ground_truth:
            np.savez(tmp / "ground_truth.npz", **{k: np.asarray(v) for k, v in ground_truth.items()})
        save_calibration(calibration, tmp / "calibration.yaml")
        meta = {"format": FORMAT, "version": VERSION, "name": path.name, "num_frames": count,
                "image_size": [int(calibration.width), int(calibration.height)], "frame_pattern": pattern,
                "provenance": provenance or {}}
        (tmp / "demo.json").write_text(json.dumps(meta, indent=2))
    return path


def load_demo(path: str | os.PathLike) -> Demo:  # noqa: C901  # each check names the file and field it refuses
    """Opens a demo directory, checking its metadata, poses and calibration (frames stay on disk)."""
    path = Path(path)
    meta_path = path / "demo.json"
    if not meta_path.is_file():
        _fail(path, "not a demo directory (no demo.json)")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as e:
        _fail(meta_path, f"not valid JSON ({e})")
    if not isinstance(meta, dict):
        _fail(meta_path, f"expected a JSON object with format, version, num_frames, ..., got {type(meta).__name__}")
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        _fail(meta_path, f"field format/version must be {FORMAT!r}/{VERSION}, "
                         f"got {meta.get('format')!r}/{meta.get('version')!r}")
    for field in ("num_frames", "image_size", "frame_pattern"):
        if field not in meta:
            _fail(meta_path, f"missing field {field}")
    _check_meta_types(meta, meta_path)
    try:
        with np.load(path / "poses.npz", allow_pickle=False) as f:
            timestamps_s, odom_poses = f["timestamps_s"].astype(np.float64), f["odom_poses"].astype(np.float64)
    except FileNotFoundError:
        _fail(path / "poses.npz", "missing (expected timestamps_s (T,) and odom_poses (T, 3))")
    except KeyError as e:
        _fail(path / "poses.npz", f"missing field {e.args[0]}")
    except NPZ_ERRORS as e:
        _fail(path / "poses.npz", f"damaged or not an .npz archive of numbers ({type(e).__name__}: {e})")
    validate_poses(timestamps_s, odom_poses, str(path / "poses.npz"))
    if len(timestamps_s) != int(meta["num_frames"]):
        _fail(path, f"demo.json num_frames is {meta['num_frames']} but poses.npz holds {len(timestamps_s)} poses")
    try:
        calibration = load_calibration(path / "calibration.yaml")
    except CalibrationError as e:
        raise DemoFormatError(str(e)) from e
    size = tuple(int(v) for v in meta["image_size"])
    if size != (calibration.width, calibration.height):
        _fail(meta_path, f"image_size {list(size)} differs from the calibration's "
                         f"{calibration.width}x{calibration.height}")
    missing = [i for i in (0, len(timestamps_s) - 1) if not (path / meta["frame_pattern"].format(i)).is_file()]
    if missing and len(timestamps_s):
        _fail(path, f"frame files missing, e.g. {meta['frame_pattern'].format(missing[0])}")
    return Demo(path=path, name=str(meta.get("name", path.name)), timestamps_s=timestamps_s, odom_poses=odom_poses,
                calibration=calibration, frame_pattern=meta["frame_pattern"], image_size=size,
                provenance=dict(meta.get("provenance", {})))


def _check_meta_types(meta: dict, meta_path: Path) -> None:
    n, size, pattern = meta["num_frames"], meta["image_size"], meta["frame_pattern"]
    if not isinstance(n, int) or isinstance(n, bool) or n < 0:
        _fail(meta_path, f"field num_frames must be an integer >= 0, got {n!r}")
    if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)):
        _fail(meta_path, f"field image_size must be [width, height] in pixels, got {size!r}")
    try:
        ok = isinstance(pattern, str) and pattern.format(0) != pattern.format(1)
    except (IndexError, KeyError, ValueError):
        ok = False
    if not ok:
        _fail(meta_path, f"field frame_pattern must be a file pattern like 'frames/{{:06d}}.png', got {pattern!r}")


def find_demos(roots: Sequence[str | os.PathLike]) -> list[Path]:
    """Demo directories under each root (a root may itself be a demo), sorted, no duplicates."""
    found: set[Path] = set()
    for root in map(Path, roots):
        if not root.exists():
            raise DemoFormatError(f"{root}: no such directory")
        if (root / "demo.json").is_file():
            found.add(root)
        else:
            found.update(p.parent for p in root.rglob("demo.json") if not p.parent.name.startswith("."))
    if not found:
        raise DemoFormatError(f"no demos (directories with demo.json) under {', '.join(map(str, roots))}")
    return sorted(found)
