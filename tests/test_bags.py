"""ROS bag import on the real Jackal odometry bag (../shared/data/bags), with a camera stream the
tests add (rosbags' writers: CompressedImage + camera_info + the real odometry, ROS 1 and ROS 2)."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vrlpap_jax import geometry
from vrlpap_jax.camera import jackal_calibration, scaled_calibration
from vrlpap_jax.cli import main as cli_main
from vrlpap_jax.io import align
from vrlpap_jax.io.bags import (
    BagError,
    BagImportConfig,
    bag_info,
    decode_frame,
    format_bag_info,
    import_bag,
    read_poses,
)
from vrlpap_jax.io.demo import find_demos, load_demo
from vrlpap_jax.synthetic import render_ground, sample_texture_image

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
REAL_BAG = SHARED / "data" / "bags" / "jackal_odometry_61s.bag"
ODOM = "/jackal_velocity_controller/odom"
IMAGE = "/camera/image/compressed"
INFO = "/camera/camera_info"
needs_bag = pytest.mark.skipif(not REAL_BAG.is_file(), reason=f"real bag not found at {REAL_BAG}")

CAMERA_RATE_HZ = 10.0
CAMERA_OFFSET_S = 0.013  # camera stamps fall between odometry samples (50 Hz): interpolation is exercised
GAP_S = (70.0, 72.5)  # no camera frames here: the import must split the demo
POSE_TOL_M = 1e-3  # SE(2) geodesic vs linear interpolation of 50 Hz odometry differ by well under this
YAW_TOL_RAD = 1e-3
TEXEL_M = 0.04
TEXTURE_ORIGIN = np.array([-14.0, -6.0])  # texture covers x, y in [-14, 27) x [-6, 35) m: the whole drive


# --------------------------------------------------------------------------- the test recording


def _odometry_raw():
    from rosbags.highlevel import AnyReader

    with AnyReader([REAL_BAG]) as reader:
        conns = [c for c in reader.connections if c.topic == ODOM]
        msgs = [(t, bytes(raw)) for _, t, raw in reader.messages(connections=conns)]
        parsed = [reader.deserialize(raw, "nav_msgs/msg/Odometry") for _, raw in msgs]
    return msgs, parsed


def _reference_poses(parsed):
    """Independent of vrlpap_jax: stamps, positions, and yaw from scipy's quaternion conversion."""
    from scipy.spatial.transform import Rotation

    t = np.array([m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for m in parsed])
    xy = np.array([[m.pose.pose.position.x, m.pose.pose.position.y] for m in parsed])
    q = np.array([[m.pose.pose.orientation.x, m.pose.pose.orientation.y, m.pose.pose.orientation.z,
                   m.pose.pose.orientation.w] for m in parsed])
    yaw = Rotation.from_quat(q).as_euler("ZYX")[:, 0]
    return t, xy, yaw


def _linear_interp(t, xy, yaw, query):
    """Reference alignment: per-coordinate linear interpolation (np.interp), unwrapped yaw."""
    unwrapped = np.unwrap(yaw)
    out = np.stack([np.interp(query, t, xy[:, 0]), np.interp(query, t, xy[:, 1]), np.interp(query, t, unwrapped)], -1)
    out[:, 2] = (out[:, 2] + np.pi) % (2 * np.pi) - np.pi
    return out


@dataclasses.dataclass
class Recording:
    calibration: object
    stamps: np.ndarray  # camera frame stamps (s)
    true_poses: np.ndarray  # poses the frames were rendered at (reference interpolation)
    jpegs: list  # frame bytes, as written into the bags
    bad_stamp: float  # stamp of the one undecodable frame
    odom_msgs: list
    odom_ref: tuple
    bags: dict  # kind -> path


def _write_ros1(path, rec, typestore):
    from rosbags.rosbag1 import Writer

    Header, Time = typestore.types["std_msgs/msg/Header"], typestore.types["builtin_interfaces/msg/Time"]
    Img, Info = typestore.types["sensor_msgs/msg/CompressedImage"], typestore.types["sensor_msgs/msg/CameraInfo"]
    with Writer(path) as w:
        odom = w.add_connection(ODOM, "nav_msgs/msg/Odometry", typestore=typestore)
        img = w.add_connection(IMAGE, "sensor_msgs/msg/CompressedImage", typestore=typestore)
        info = w.add_connection(INFO, "sensor_msgs/msg/CameraInfo", typestore=typestore)
        for t, raw in rec.odom_msgs:
            w.write(odom, t, raw)  # the real messages, byte for byte
        for k, (stamp, data) in enumerate(_frames_with_bad(rec)):
            header = Header(seq=k, stamp=Time(sec=int(stamp), nanosec=round((stamp % 1) * 1e9)), frame_id="camera")
            ns = round(stamp * 1e9) + 2_000_000  # received 2 ms after the exposure
            w.write(img, ns, typestore.serialize_ros1(Img(header=header, format="bgr8; jpeg compressed bgr8",
                                                          data=np.frombuffer(data, np.uint8)), Img.__msgtype__))
            if k % 10 == 0:
                w.write(info, ns, typestore.serialize_ros1(_camera_info(Info, header, rec.calibration, ros1=True),
                                                           Info.__msgtype__))


def _write_ros2(path, rec, typestore1, typestore2, plugin):
    from rosbags.rosbag2 import Writer

    Header, Time = typestore2.types["std_msgs/msg/Header"], typestore2.types["builtin_interfaces/msg/Time"]
    Img, Info = typestore2.types["sensor_msgs/msg/CompressedImage"], typestore2.types["sensor_msgs/msg/CameraInfo"]
    with Writer(path, version=9, storage_plugin=plugin) as w:
        odom = w.add_connection(ODOM, "nav_msgs/msg/Odometry", typestore=typestore2)
        img = w.add_connection(IMAGE, "sensor_msgs/msg/CompressedImage", typestore=typestore2)
        info = w.add_connection(INFO, "sensor_msgs/msg/CameraInfo", typestore=typestore2)
        for t, raw in rec.odom_msgs:
            m1 = typestore1.deserialize_ros1(raw, "nav_msgs/msg/Odometry")
            m2 = dataclasses.replace(m1, header=Header(stamp=m1.header.stamp, frame_id=m1.header.frame_id))
            w.write(odom, t, typestore2.serialize_cdr(m2, "nav_msgs/msg/Odometry"))
        for k, (stamp, data) in enumerate(_frames_with_bad(rec)):
            header = Header(stamp=Time(sec=int(stamp), nanosec=round((stamp % 1) * 1e9)), frame_id="camera")
            ns = round(stamp * 1e9) + 2_000_000
            w.write(img, ns, typestore2.serialize_cdr(Img(header=header, format="jpeg",
                                                          data=np.frombuffer(data, np.uint8)), Img.__msgtype__))
            if k % 10 == 0:
                w.write(info, ns, typestore2.serialize_cdr(_camera_info(Info, header, rec.calibration, ros1=False),
                                                           Info.__msgtype__))


def _camera_info(Info, header, cal, ros1: bool):
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    Roi = store.types["sensor_msgs/msg/RegionOfInterest"]
    P = np.column_stack([cal.K, np.zeros(3)])
    fields = dict(header=header, height=cal.height, width=cal.width, distortion_model="plumb_bob",
                  binning_x=0, binning_y=0, roi=Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
    arrays = dict(D=np.asarray(cal.dist, float), K=cal.K.ravel().astype(float), R=np.eye(3).ravel(), P=P.ravel())
    fields.update(arrays if ros1 else {k.lower(): v for k, v in arrays.items()})
    return Info(**fields)


def _frames_with_bad(rec):
    frames = list(zip(rec.stamps.tolist(), rec.jpegs, strict=True))
    frames.append((rec.bad_stamp, b"\xff\xd8\xff\xe0 this is not a JPEG"))
    return sorted(frames)


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Recording:
    if not REAL_BAG.is_file():
        pytest.skip(f"real bag not found at {REAL_BAG}")
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.typesys import Stores, get_typestore

    msgs, parsed = _odometry_raw()
    t, xy, yaw = _reference_poses(parsed)
    stamps = np.arange(t[0] + 0.25 + CAMERA_OFFSET_S, t[-1] - 0.25, 1.0 / CAMERA_RATE_HZ)
    stamps = stamps[(stamps < GAP_S[0]) | (stamps > GAP_S[1])]
    true_poses = _linear_interp(t, xy, yaw, stamps)
    cal = scaled_calibration(jackal_calibration(), 0.125)  # 160x90
    camera = cal.camera()
    texture = jnp.asarray(sample_texture_image(1024, seed=3))
    render = jax.jit(lambda pose: render_ground(camera, texture, jnp.asarray(TEXTURE_ORIGIN), TEXEL_M, pose))
    jpegs = []
    for pose in true_poses:
        rgb = np.asarray(render(jnp.asarray(pose, jnp.float32)))
        _, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])
        jpegs.append(buf.tobytes())
    rec = Recording(calibration=cal, stamps=stamps, true_poses=true_poses, jpegs=jpegs,
                    bad_stamp=float(stamps[100] + 0.05), odom_msgs=msgs, odom_ref=(t, xy, yaw), bags={})
    root = tmp_path_factory.mktemp("bags")
    ts1, ts2 = get_typestore(Stores.ROS1_NOETIC), get_typestore(Stores.ROS2_HUMBLE)
    rec.bags["ros1"] = root / "camera_odom.bag"
    _write_ros1(rec.bags["ros1"], rec, ts1)
    rec.bags["db3"] = root / "camera_odom_db3"
    _write_ros2(rec.bags["db3"], rec, ts1, ts2, StoragePlugin.SQLITE3)
    rec.bags["mcap"] = root / "camera_odom_mcap"
    _write_ros2(rec.bags["mcap"], rec, ts1, ts2, StoragePlugin.MCAP)
    return rec


# --------------------------------------------------------------------------- bag-info, reading odometry


@needs_bag
def test_bag_info_of_the_real_bag(capsys):
    summary = bag_info([REAL_BAG])
    assert summary.ros_version == 1
    topics = {t.name: (t.msgtype, t.count) for t in summary.topics}
    assert topics == {"/imu/data": ("sensor_msgs/msg/Imu", 3061), ODOM: ("nav_msgs/msg/Odometry", 3060)}
    assert summary.duration_s == pytest.approx(61.2, abs=0.05)
    assert not summary.ready
    assert cli_main(["bag-info", str(REAL_BAG)]) == 0
    out = capsys.readouterr().out
    assert "no, it lacks a camera image topic" in out and ODOM in out and "50.0 Hz" in out
    assert format_bag_info(summary) in out


@needs_bag
def test_reads_the_real_odometry_like_an_independent_parser():
    _, parsed = _odometry_raw()
    t_ref, xy_ref, yaw_ref = _reference_poses(parsed)
    t, poses = read_poses([REAL_BAG], ODOM)
    np.testing.assert_allclose(t, t_ref, atol=1e-9)
    np.testing.assert_allclose(poses[:, :2], xy_ref, atol=1e-12)
    np.testing.assert_allclose(geometry.wrap_angle(poses[:, 2] - yaw_ref), 0.0, atol=1e-9)
    assert np.all(np.diff(t) > 0) and len(t) == 3060
    # The path the Jackal drove: ~84 m in 61 s.
    assert np.sum(np.hypot(*np.diff(poses[:, :2], axis=0).T)) == pytest.approx(84.2, abs=0.5)


def test_bag_info_of_the_test_bags(recording):
    for kind, path in recording.bags.items():
        summary = bag_info([path])
        assert summary.ready, kind
        counts = {t.name: t.count for t in summary.topics}
        assert counts[IMAGE] == len(recording.stamps) + 1 and counts[ODOM] == 3060, kind
        assert summary.ros_version == (1 if kind == "ros1" else 2)
        details = {t.name: t.detail for t in summary.topics}
        assert details[IMAGE].startswith("160x90 ") and details[INFO].startswith("160x90 plumb_bob, fx 77.9")
        assert details[ODOM] == "frame odom -> base_link"


# --------------------------------------------------------------------------- import


@pytest.fixture(scope="module")
def imported(recording, tmp_path_factory):
    """Each test bag imported with camera_info intrinsics + the built-in mounting (extrinsics)."""
    out = {}
    for kind, path in recording.bags.items():
        root = tmp_path_factory.mktemp(f"demos_{kind}")
        report = import_bag([path], root, IMAGE, ODOM, camera_info_topic=INFO,
                            base_from_camera=recording.calibration.base_from_camera,
                            config=BagImportConfig(max_rate_hz=0.0))
        out[kind] = (root, report)
    return out


@pytest.mark.parametrize("kind", ["ros1", "db3", "mcap"])
def test_import_aligns_real_odometry_to_the_camera_frames(recording, imported, kind):
    root, report = imported[kind]
    demos = [load_demo(p) for p in find_demos([root])]
    assert len(demos) >= 2  # split at the camera gap
    assert report.dropped.get("undecodable") == 1
    stamp_index = {round(s, 6): i for i, s in enumerate(recording.stamps)}
    used = 0
    for demo in demos:
        idx = np.array([stamp_index[round(s, 6)] for s in demo.timestamps_s])  # every stamp is a camera stamp
        np.testing.assert_allclose(demo.odom_poses[:, :2], recording.true_poses[idx, :2], atol=POSE_TOL_M)
        np.testing.assert_allclose(geometry.wrap_angle(demo.odom_poses[:, 2] - recording.true_poses[idx, 2]), 0,
                                   atol=YAW_TOL_RAD)
        # The JPEG bytes from the bag are stored as they are (no re-encoding), frame i <-> pose i.
        for i in (0, demo.num_frames // 2, demo.num_frames - 1):
            assert demo.frame_path(i).read_bytes() == recording.jpegs[idx[i]]
        assert demo.frame(0).shape == (90, 160, 3)
        assert not np.any((demo.timestamps_s > GAP_S[0]) & (demo.timestamps_s < GAP_S[1]))
        assert demo.provenance["image_topic"] == IMAGE and demo.provenance["source"] == "rosbag"
        np.testing.assert_allclose(demo.calibration.K, recording.calibration.K, atol=1e-9)
        np.testing.assert_allclose(demo.calibration.base_from_camera, recording.calibration.base_from_camera,
                                   atol=1e-9)
        used += demo.num_frames
    # Every decodable frame is either in a demo or counted.
    dropped = sum(v for k, v in report.dropped.items() if k != "undecodable")
    assert used + dropped == len(recording.stamps)
    assert report.frames_in_window == len(recording.stamps) + 1


def test_import_drops_the_final_stop_and_respects_the_window(recording, tmp_path):
    t, xy, _ = recording.odom_ref
    bag_start = recording.odom_msgs[0][0] * 1e-9
    split = align.SplitConfig(min_stop_s=1.0)
    report = import_bag([recording.bags["ros1"]], tmp_path, IMAGE, ODOM, calibration=recording.calibration,
                        start_s=30.0, end_s=61.5, config=BagImportConfig(max_rate_hz=5.0, split=split))
    demos = [load_demo(p) for p in find_demos([tmp_path])]
    stamps = np.concatenate([d.timestamps_s for d in demos])
    assert stamps.min() >= bag_start + 30.0 - 0.01
    assert np.all(np.diff(stamps) >= 0.19)  # 5 Hz of a 10 Hz camera
    # The Jackal stands still for the last seconds of the bag: those frames are dropped as a stop.
    speed = np.hypot(*np.diff(xy, axis=0).T) / np.diff(t)
    still_since = t[1:][np.flatnonzero(speed > 0.05)[-1]]
    assert recording.stamps[-1] - still_since > split.min_stop_s
    assert report.dropped["stopped"] > 0 and stamps.max() <= still_since + 0.2
    assert report.dropped["rate limit"] > 0
    overview = cv2.imread(report.overviews[0])
    assert overview is not None and overview.shape == (600, 600, 3)


def test_a_recording_split_into_several_ros1_files_imports_as_one(recording, imported, tmp_path):
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag1 import Writer

    with AnyReader([recording.bags["ros1"]]) as reader:
        messages = [(c.topic, c.msgtype, c.msgdef.data, c.digest, t, bytes(raw)) for c, t, raw in reader.messages()]
    middle = messages[len(messages) // 2][4]
    parts = [tmp_path / "rec_0.bag", tmp_path / "rec_1.bag"]  # like rosbag record --split
    for k, path in enumerate(parts):
        with Writer(path) as w:
            conns = {}
            for topic, msgtype, msgdef, digest, t, raw in messages:
                if (t < middle) != (k == 0):
                    continue
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, msgtype, msgdef=msgdef, md5sum=digest)
                w.write(conns[topic], t, raw)
    report = import_bag(parts[::-1], tmp_path / "demos", IMAGE, ODOM, camera_info_topic=INFO,
                        base_from_camera=recording.calibration.base_from_camera,
                        config=BagImportConfig(max_rate_hz=0.0))
    whole = [load_demo(p) for p in find_demos([imported["ros1"][0]])]
    split = [load_demo(p) for p in find_demos([tmp_path / "demos"])]
    assert len(split) == len(whole) and report.dropped == imported["ros1"][1].dropped
    for a, b in zip(whole, split, strict=True):
        np.testing.assert_array_equal(a.timestamps_s, b.timestamps_s)
        np.testing.assert_array_equal(a.odom_poses, b.odom_poses)


def test_import_bag_command_with_mounting_and_time_source(recording, tmp_path, capsys):
    out = tmp_path / "demos"
    args = ["import-bag", str(recording.bags["mcap"]), "--out", str(out), "--image-topic", IMAGE,
            "--odom-topic", ODOM, "--camera-info-topic", INFO, "--mounting", "height_m=0.6", "pitch_deg=25",
            "x_m=0.15", "--max-rate", "2", "--time-source", "bag", "--config", "tiny"]
    assert cli_main(args) == 0
    text = capsys.readouterr().out
    assert "wrote" in text and "demo(s)" in text
    demo = load_demo(find_demos([out])[0])
    np.testing.assert_allclose(demo.calibration.base_from_camera, recording.calibration.base_from_camera, atol=1e-9)
    assert (demo.path / "config.json").is_file()
    assert demo.provenance["time_source"] == "bag"
    # Bag receive times are 2 ms after the header stamps.
    stamp_set = recording.stamps + 0.002
    assert np.min(np.abs(stamp_set[None, :] - demo.timestamps_s[:, None]), axis=1).max() < 1e-6
    # Existing demos are not overwritten.
    assert cli_main(args) == 2
    assert "already exists" in capsys.readouterr().err


def test_import_with_an_original_runtime_calibration_file(recording, tmp_path, capsys):
    """The original runtime's K/D/H file has no image size: it comes from the bag's frames."""
    from vrlpap_jax.calibration import original_runtime_rows

    cal = recording.calibration
    fs = cv2.FileStorage(str(tmp_path / "camera_calibration.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("D", np.asarray(cal.dist, float).reshape(1, 5))
    fs.write("K", np.asarray(cal.K, float))
    fs.write("H", original_runtime_rows(cal))
    fs.release()
    assert "image_width" not in (tmp_path / "camera_calibration.yaml").read_text()
    out = tmp_path / "demos"
    assert cli_main(["import-bag", str(recording.bags["ros1"]), "--out", str(out), "--image-topic", IMAGE,
                     "--odom-topic", ODOM, "--calibration", str(tmp_path / "camera_calibration.yaml")]) == 0
    demo = load_demo(find_demos([out])[0])
    assert (demo.calibration.width, demo.calibration.height) == (160, 90)
    H, H_ref = demo.calibration.ground_homography(), cal.ground_homography()
    np.testing.assert_allclose(H / H[2, 2], H_ref / H_ref[2, 2], rtol=1e-4, atol=1e-4)
    capsys.readouterr()


def test_poses_from_tf(recording, tmp_path):
    """Bags without an odometry topic: the robot's pose is one transform of /tf."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    t, xy, yaw = recording.odom_ref

    def transform(stamp, parent, child, x, y, theta):
        sec = int(stamp)
        return T["geometry_msgs/msg/TransformStamped"](
            header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](
                sec=sec, nanosec=round((stamp - sec) * 1e9)), frame_id=parent), child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=x, y=y, z=0.0),
                rotation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=np.sin(theta / 2), w=np.cos(theta / 2))))

    bag = tmp_path / "tf_bag"
    Img, Header, Time = T["sensor_msgs/msg/CompressedImage"], T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        tf = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=ts)
        img = w.add_connection(IMAGE, Img.__msgtype__, typestore=ts)
        for stamp, (x, y), theta in zip(t, xy, yaw, strict=True):
            msg = T["tf2_msgs/msg/TFMessage"](transforms=[
                transform(stamp, "base_link", "camera_link", 0.15, 0.0, 0.0),  # another pair in the same message
                transform(stamp, "/odom", "base_link", x, y, theta)])
            w.write(tf, round(stamp * 1e9), ts.serialize_cdr(msg, "tf2_msgs/msg/TFMessage"))
        for stamp, data in zip(recording.stamps, recording.jpegs, strict=True):
            header = Header(stamp=Time(sec=int(stamp), nanosec=round((stamp % 1) * 1e9)), frame_id="camera")
            w.write(img, round(stamp * 1e9), ts.serialize_cdr(Img(header=header, format="jpeg",
                                                                  data=np.frombuffer(data, np.uint8)), Img.__msgtype__))
    summary = bag_info([bag])
    assert summary.ready and "odom -> base_link" in {x.name: x.detail for x in summary.topics}["/tf"]
    with pytest.raises(BagError, match=r"--tf-frames PARENT CHILD.*base_link -> camera_link \(3060\), "
                                       r"odom -> base_link \(3060\)"):
        import_bag([bag], tmp_path / "a", IMAGE, "/tf", calibration=recording.calibration)
    with pytest.raises(BagError, match="no transform map -> base_link"):
        import_bag([bag], tmp_path / "b", IMAGE, "/tf", calibration=recording.calibration,
                   tf_frames=("map", "base_link"))
    out = tmp_path / "demos"
    assert cli_main(["import-bag", str(bag), "--out", str(out), "--image-topic", IMAGE, "--odom-topic", "/tf",
                     "--tf-frames", "odom", "base_link", "--calibration", str(_saved(recording.calibration, tmp_path)),
                     "--max-rate", "0"]) == 0
    stamp_index = {round(x, 6): i for i, x in enumerate(recording.stamps)}
    for demo in (load_demo(p) for p in find_demos([out])):
        idx = np.array([stamp_index[round(x, 6)] for x in demo.timestamps_s])
        np.testing.assert_allclose(demo.odom_poses[:, :2], recording.true_poses[idx, :2], atol=POSE_TOL_M)


def _saved(cal, directory):
    from vrlpap_jax.calibration import save_calibration

    return save_calibration(cal, directory / "calibration.yaml")


# --------------------------------------------------------------------------- errors


@needs_bag
def test_a_bag_without_images_names_what_is_missing_and_what_is_there(tmp_path, capsys):
    with pytest.raises(BagError, match=r"no topic /camera/image/compressed \(image topic\).*"
                                       r"/imu/data \(sensor_msgs/msg/Imu, 3061\)"):
        import_bag([REAL_BAG], tmp_path, IMAGE, ODOM, calibration=jackal_calibration())
    code = cli_main(["import-bag", str(REAL_BAG), "--out", str(tmp_path), "--image-topic", IMAGE, "--odom-topic",
                     "/odom", "--calibration", str(tmp_path / "none.yaml")])
    assert code == 2 and "calibration file not found" in capsys.readouterr().err


def test_wrong_topic_type_missing_extrinsics_and_clock_mismatch(recording, tmp_path):
    bag = recording.bags["db3"]
    with pytest.raises(BagError, match="topic /camera/camera_info is sensor_msgs/msg/CameraInfo, but the image"):
        import_bag([bag], tmp_path, INFO, ODOM, calibration=recording.calibration)
    with pytest.raises(BagError, match="camera_info carries no extrinsics"):
        import_bag([bag], tmp_path, IMAGE, ODOM, camera_info_topic=INFO)
    with pytest.raises(BagError, match=f"no topic /odom .*{ODOM}"):
        import_bag([bag], tmp_path, IMAGE, "/odom", calibration=recording.calibration)


def test_given_extrinsics_replace_the_calibration_files(recording, tmp_path):
    from vrlpap_jax.camera import base_from_camera_mounting

    other = dataclasses.replace(recording.calibration,
                                base_from_camera=base_from_camera_mounting(1.0, pitch=np.deg2rad(40.0)))
    report = import_bag([recording.bags["db3"]], tmp_path, IMAGE, ODOM, calibration=other,
                        base_from_camera=recording.calibration.base_from_camera)
    demo = load_demo(report.demos[0]["path"])
    np.testing.assert_allclose(demo.calibration.base_from_camera, recording.calibration.base_from_camera, atol=1e-9)
    assert report.calibration_source == "calibration file + given extrinsics"


def test_frames_outside_the_poses_are_never_extrapolated(recording, tmp_path):
    t, _, _ = recording.odom_ref
    report = import_bag([recording.bags["ros1"]], tmp_path, IMAGE, ODOM, calibration=recording.calibration,
                        config=BagImportConfig(max_rate_hz=0.0))
    for demo in (load_demo(p) for p in find_demos([tmp_path])):
        assert demo.timestamps_s.min() >= t[0] and demo.timestamps_s.max() <= t[-1]
    assert report.demos


@needs_bag
def test_truncated_bags_fail_with_a_clear_error(recording, tmp_path):
    half = tmp_path / "half.bag"
    half.write_bytes(REAL_BAG.read_bytes()[: REAL_BAG.stat().st_size // 2])
    with pytest.raises(BagError, match=r"half\.bag: cannot read the bag .*truncated or damaged"):
        bag_info([half])
    for kind in ("db3", "mcap"):
        cut = tmp_path / f"cut_{kind}"
        shutil.copytree(recording.bags[kind], cut)
        storage = next(p for p in cut.iterdir() if p.suffix in (".db3", ".mcap"))
        storage.write_bytes(storage.read_bytes()[: storage.stat().st_size // 3])
        with pytest.raises(BagError, match=f"cut_{kind}.*(truncated or damaged|cannot read)"):
            import_bag([cut], tmp_path / kind, IMAGE, ODOM, calibration=recording.calibration)
    with pytest.raises(BagError, match="a directory without metadata.yaml is not a ROS 2 bag"):
        bag_info([tmp_path])


def test_lone_ros2_storage_files_read_like_their_bag(recording, tmp_path):
    """An .mcap or .db3 without its metadata.yaml (e.g. from another recorder) reads by itself."""
    for kind, suffix in (("mcap", ".mcap"), ("db3", ".db3")):
        lone = tmp_path / f"lone{suffix}"
        shutil.copy(next(recording.bags[kind].glob(f"*{suffix}")), lone)
        inside = next(recording.bags[kind].glob(f"*{suffix}"))
        assert bag_info([lone]).topics == bag_info([recording.bags[kind]]).topics == bag_info([inside]).topics
        t, poses = read_poses([lone], ODOM)
        t_dir, poses_dir = read_poses([recording.bags[kind]], ODOM)
        np.testing.assert_array_equal(t, t_dir)
        np.testing.assert_array_equal(poses, poses_dir)


@needs_bag
def test_reindex_salvages_the_readable_part_of_a_truncated_bag(tmp_path, capsys):
    half = tmp_path / "half.bag"
    half.write_bytes(REAL_BAG.read_bytes()[: REAL_BAG.stat().st_size // 2])
    assert cli_main(["bag-info", str(half)]) == 2
    assert "vrlpap bag-reindex" in capsys.readouterr().err
    assert cli_main(["bag-reindex", str(half), "--out", str(tmp_path / "fixed.bag")]) == 0
    t_full, poses_full = read_poses([REAL_BAG], ODOM)
    t, poses = read_poses([tmp_path / "fixed.bag"], ODOM)
    # bz2 chunks decode only whole: the complete chunks (about 28 of 61 s) come back exactly.
    assert 0.4 * len(t_full) < len(t) < 0.5 * len(t_full)
    np.testing.assert_array_equal(t, t_full[: len(t)])
    np.testing.assert_array_equal(poses, poses_full[: len(t)])


def test_reindex_keeps_the_messages_of_a_partly_written_lz4_chunk(recording, tmp_path):
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag1 import Writer

    from vrlpap_jax.io.reindex import reindex_ros1_bag

    # The recording again as an LZ4 bag of ONE chunk, cut in its middle: only a reader of partly
    # written chunks gets anything back.
    with AnyReader([recording.bags["ros1"]]) as reader:
        messages = [(c.topic, c.msgtype, c.msgdef.data, c.digest, t, bytes(raw))
                    for c, t, raw in reader.messages()]
    src = tmp_path / "lz4.bag"
    writer = Writer(src)
    writer.set_compression(Writer.CompressionFormat.LZ4)
    writer.chunk_threshold = 1 << 40  # never start a second chunk (rosbags has no setter)
    conns = {}
    with writer:
        for topic, msgtype, msgdef, digest, t, raw in messages:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, msgdef=msgdef, md5sum=digest)
            writer.write(conns[topic], t, raw)
    data = src.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: int(len(data) * 0.55)])
    stats = reindex_ros1_bag(cut, tmp_path / "fixed.bag")
    with AnyReader([tmp_path / "fixed.bag"]) as reader:
        salvaged = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
    original = {(topic, t, raw) for topic, _, _, _, t, raw in messages}
    assert set(salvaged) <= original  # byte-exact, nothing invented
    assert stats["chunks"] == 1
    assert len(salvaged) == stats["messages"] > 0.45 * len(messages)
    report = import_bag([tmp_path / "fixed.bag"], tmp_path / "demos", IMAGE, ODOM, calibration=recording.calibration)
    assert report.demos


@pytest.mark.parametrize("compressed", [False, True])
def test_reindex_salvages_a_truncated_mcap(recording, tmp_path, capsys, compressed):
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    with AnyReader([recording.bags["mcap"]]) as reader:
        messages = [(c.topic, c.msgtype, t, bytes(raw)) for c, t, raw in reader.messages()]  # in time order
    src = tmp_path / "rec"
    writer = Writer(src, version=9, storage_plugin=StoragePlugin.MCAP)
    if compressed:
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)  # zstd chunks
    conns = {}
    with writer:
        for topic, msgtype, t, raw in messages:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
            writer.write(conns[topic], t, raw)
    data = next(src.glob("*.mcap")).read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    assert cli_main(["bag-info", str(cut)]) == 2
    assert "vrlpap bag-reindex" in capsys.readouterr().err
    assert cli_main(["bag-reindex", str(cut), "--out", str(tmp_path / "fixed")]) == 0
    with AnyReader([tmp_path / "fixed"]) as reader:
        salvaged = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
    original = {(topic, t, raw) for topic, _, t, raw in messages}
    assert set(salvaged) <= original  # byte-exact, nothing invented
    assert len(salvaged) > 0.5 * len(messages)
    report = import_bag([tmp_path / "fixed"], tmp_path / "demos", IMAGE, ODOM, camera_info_topic=INFO,
                        base_from_camera=recording.calibration.base_from_camera)
    assert report.demos


# --------------------------------------------------------------------------- frames and alignment


class _Msg:
    def __init__(self, **kw):
        self.__dict__.update(kw)


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "mono8", "mono16", "bayer_rggb8", "uyvy"])
def test_raw_image_encodings_against_opencv(encoding):
    rng = np.random.default_rng(0)
    h, w, pad = 6, 8, 4
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    if encoding in ("rgb8", "bgr8", "rgba8"):
        body = {"rgb8": rgb, "bgr8": rgb[..., ::-1], "rgba8": np.dstack([rgb, np.full((h, w), 7, np.uint8)])}[encoding]
        expected = rgb
    elif encoding == "mono8":
        body, expected = rgb[..., 0], np.repeat(rgb[..., :1], 3, -1)
    elif encoding == "mono16":
        grey16 = rng.integers(0, 65536, (h, w), dtype=np.uint16)
        body, expected = grey16.astype("<u2").view(np.uint8).reshape(h, 2 * w), np.repeat((grey16 >> 8)[..., None], 3,
                                                                                           -1).astype(np.uint8)
    elif encoding == "bayer_rggb8":
        body = rng.integers(0, 256, (h, w), dtype=np.uint8)
        # OpenCV names an RGGB mosaic BayerBG (test_bayer_rggb_keeps_red... checks the colours).
        expected = cv2.cvtColor(body, cv2.COLOR_BayerBG2RGB)
    else:
        body = rng.integers(0, 256, (h, 2 * w), dtype=np.uint8)
        expected = cv2.cvtColor(body.reshape(h, w, 2), cv2.COLOR_YUV2RGB_UYVY)
    flat = np.ascontiguousarray(body).reshape(h, -1)
    step = flat.shape[1] + pad  # rows padded: step > width * bytes per pixel
    data = np.zeros((h, step), np.uint8)
    data[:, : flat.shape[1]] = flat
    msg = _Msg(encoding=encoding, height=h, width=w, step=step, is_bigendian=0, data=data.ravel())
    out, encoded = decode_frame(msg, "sensor_msgs/msg/Image")
    assert encoded is None
    np.testing.assert_array_equal(out, expected)


def test_bayer_rggb_keeps_red_where_the_mosaic_has_it():
    body = np.zeros((8, 8), np.uint8)
    body[0::2, 0::2] = 200  # R sites of an RGGB mosaic
    msg = _Msg(encoding="bayer_rggb8", height=8, width=8, step=8, is_bigendian=0, data=body.ravel())
    out, _ = decode_frame(msg, "sensor_msgs/msg/Image")
    assert out[2:6, 2:6, 0].mean() > 150 and out[2:6, 2:6, 1].mean() < 30 and out[2:6, 2:6, 2].mean() < 30


def test_compressed_frames_keep_their_bytes_and_bad_ones_raise():
    from vrlpap_jax.io.bags import FrameError

    rgb = np.zeros((4, 6, 3), np.uint8)
    rgb[..., 0] = 255
    _, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    out, encoded = decode_frame(_Msg(format="png", data=np.frombuffer(png.tobytes(), np.uint8)),
                                "sensor_msgs/msg/CompressedImage")
    np.testing.assert_array_equal(out, rgb)
    assert encoded == (png.tobytes(), ".png")
    with pytest.raises(FrameError, match="does not decode"):
        decode_frame(_Msg(format="jpeg", data=np.frombuffer(b"\xff\xd8\xffxx", np.uint8)),
                     "sensor_msgs/msg/CompressedImage")
    with pytest.raises(FrameError, match="compressedDepth"):
        decode_frame(_Msg(format="16UC1; compressedDepth", data=np.frombuffer(png.tobytes(), np.uint8)),
                     "sensor_msgs/msg/CompressedImage")
    with pytest.raises(FrameError, match="not supported"):
        decode_frame(_Msg(encoding="32FC1", height=1, width=1, step=4, is_bigendian=0, data=np.zeros(4, np.uint8)),
                     "sensor_msgs/msg/Image")


def _arc(v, w, t, start=np.zeros(3)):
    """Exact constant-twist motion (independent closed form): pose at times t (T,)."""
    theta = start[2] + w * t
    if abs(w) < 1e-12:
        x, y = start[0] + v * t * np.cos(start[2]), start[1] + v * t * np.sin(start[2])
    else:
        r = v / w
        x = start[0] + r * (np.sin(theta) - np.sin(start[2]))
        y = start[1] - r * (np.cos(theta) - np.cos(start[2]))
    return np.stack([x, y, geometry.wrap_angle(theta)], -1)


INTERP_TOL = 1e-9


@pytest.mark.parametrize("v,w", [(1.0, 0.0), (1.5, 1.2), (0.3, -2.5), (0.0, 1.0)])
def test_se2_interpolation_is_exact_on_arcs(v, w):
    coarse = np.linspace(0.0, 3.0, 7)  # 0.5 s apart: up to 1.25 rad between samples
    start = np.array([2.0, -1.0, 3.0])
    fine = np.linspace(0.0, 3.0, 301)
    out, valid = align.interpolate_poses(coarse, _arc(v, w, coarse, start), fine)
    assert valid.all()
    ref = _arc(v, w, fine, start)
    np.testing.assert_allclose(out[:, :2], ref[:, :2], atol=INTERP_TOL)
    np.testing.assert_allclose(geometry.wrap_angle(out[:, 2] - ref[:, 2]), 0.0, atol=INTERP_TOL)


def test_interpolation_never_extrapolates_and_respects_gaps():
    t = np.array([0.0, 1.0, 2.0, 5.0])
    poses = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [5, 0, 0]], float)
    out, valid = align.interpolate_poses(t, poses, np.array([-0.1, 0.0, 0.5, 2.0, 3.0, 5.0, 5.01]), max_gap_s=1.5)
    np.testing.assert_array_equal(valid, [False, True, True, True, False, True, False])
    np.testing.assert_allclose(out[valid, 0], [0.0, 0.5, 2.0, 5.0])
    assert np.isnan(out[~valid]).all()
    # At the samples themselves the data comes back unchanged (the 5.0 sample sits after a 3 s gap).
    out, valid = align.interpolate_poses(t, poses, t, max_gap_s=1.5)
    assert valid.all()
    np.testing.assert_allclose(out, poses)
    # An odometry jump (10 m in 0.1 s) is not interpolated across.
    t = np.array([0.0, 0.1, 0.2, 0.3])
    poses = np.array([[0, 0, 0], [0.1, 0, 0], [10.1, 0, 0], [10.2, 0, 0]], float)
    _, valid = align.interpolate_poses(t, poses, np.array([0.05, 0.15, 0.2, 0.25]), max_speed_mps=5.0)
    np.testing.assert_array_equal(valid, [True, False, True, True])


@settings(max_examples=80, deadline=None)
@given(st.floats(-3, 3), st.floats(-3, 3), st.floats(-3.1, 3.1))
def test_se2_log_inverts_exp(vx, vy, w):
    xi = np.array([vx, vy, w])
    np.testing.assert_allclose(geometry.se2_log(geometry.se2_exp(xi)), xi, atol=1e-9)


def test_se2_exp_is_continuous_through_the_small_angle_series():
    for w in (0.9 * geometry.SMALL_ANGLE_RAD, 1.1 * geometry.SMALL_ANGLE_RAD):
        np.testing.assert_allclose(geometry.se2_exp(np.array([1.0, 0.5, w])), _arc_pose(1.0, 0.5, w), atol=1e-12)


def _arc_pose(vx, vy, w):
    """Closed-form exp of the twist (vx, vy, w) with a numerically safe w -> 0 (a Taylor step)."""
    if abs(w) < 1e-3:
        a, b = 1 - w * w / 6 + w ** 4 / 120, w / 2 - w ** 3 / 24
    else:
        a, b = np.sin(w) / w, (1 - np.cos(w)) / w
    return np.array([a * vx - b * vy, b * vx + a * vy, w])


@settings(max_examples=60, deadline=None)
@given(st.floats(-5, 5), st.floats(-5, 5), st.floats(-3.1, 3.1), st.floats(0, 1),
       st.lists(st.floats(-2, 2), min_size=6, max_size=6))
def test_interpolation_commutes_with_moving_the_world(gx, gy, gth, alpha, rel):
    """Left-invariance: interpolating moved poses = moving the interpolated pose; endpoints exact."""
    a = np.array(rel[:3])
    b = geometry.se2_compose(a, np.array([rel[3], rel[4], rel[5] * 1.5]))
    g = np.array([gx, gy, gth])
    t, q = np.array([0.0, 1.0]), np.array([alpha])
    out, _ = align.interpolate_poses(t, np.stack([a, b]), q)
    moved, _ = align.interpolate_poses(t, geometry.se2_compose(g[None], np.stack([a, b])), q)
    np.testing.assert_allclose(moved[0, :2], geometry.se2_compose(g, out[0])[:2], atol=1e-9)
    assert abs(geometry.wrap_angle(moved[0, 2] - geometry.se2_compose(g, out[0])[2])) < 1e-9
    ends, _ = align.interpolate_poses(t, np.stack([a, b]), t)
    np.testing.assert_allclose(ends[:, :2], np.stack([a, b])[:, :2], atol=1e-12)


def test_split_segments_cuts_at_gaps_stops_and_missing_poses():
    cfg = align.SplitConfig(max_frame_gap_s=0.5, min_stop_s=1.0, min_frames=3, min_length_m=0.1)
    t = np.arange(0, 10, 0.1)
    x = np.where(t < 4, t, 4.0) + np.where(t > 6, t - 6, 0.0)  # drives, stands 4..6 s, drives on
    poses = np.stack([x, np.zeros_like(t), np.zeros_like(t)], -1)
    valid = np.ones(len(t), bool)
    valid[85:88] = False  # a hole in the odometry
    keep = np.ones(len(t), bool)
    keep[20:28] = False  # a camera gap of 0.9 s
    segs, dropped = align.split_segments(t[keep], poses[keep], valid[keep], cfg)
    bounds = [(round(t[keep][s.indices[0]], 1), round(t[keep][s.indices[-1]], 1), s.reason) for s in segs]
    assert bounds == [(0.0, 1.9, "start"), (2.8, 4.0, "gap"), (6.0, 8.4, "stop"), (8.8, 9.9, "no pose")]
    assert dropped["no pose"] == 3 and dropped["stopped"] == 19
    assert np.array_equal(align.rate_limit(np.arange(0, 1, 1 / 30), 10.0), np.arange(0, 30, 3))
    # Long pieces are cut into equal parts.
    segs, _ = align.split_segments(t, np.stack([t, 0 * t, 0 * t], -1), np.ones(len(t), bool),
                                   dataclasses.replace(cfg, max_duration_s=4.0))
    assert [s.reason for s in segs] == ["start", "length", "length"]
    sizes = [len(s.indices) for s in segs]
    assert max(sizes) - min(sizes) <= 1 and all(t[s.indices[-1]] - t[s.indices[0]] <= 4.0 for s in segs)
    assert np.array_equal(np.concatenate([s.indices for s in segs]), np.arange(len(t)))


# --------------------------------------------------------------------------- imported demos train


@pytest.fixture(scope="module")
def imported_for_training(recording, tmp_path_factory):
    root = tmp_path_factory.mktemp("train_demos")
    import_bag([recording.bags["ros1"]], root, IMAGE, ODOM, calibration=recording.calibration,
               config=BagImportConfig(max_rate_hz=5.0))
    return root, [load_demo(p) for p in find_demos([root])]


def test_imported_demos_yield_triplets(imported_for_training):
    from vrlpap_jax.config import load_config
    from vrlpap_jax.triplets import build_dataset

    _, demos = imported_for_training
    config = load_config("tiny")
    dataset = build_dataset(demos, config.tiles.patch, config.triplets)
    assert all(r.kept for r in dataset.reports), [r.reason for r in dataset.reports]
    assert len(dataset.triplets.frame_a) > 1000
    assert dataset.frames.shape[1:] == (90, 160, 3)


@pytest.mark.slow  # ~30 s on 2 cores: compiles the tiny f_vis / J_c train steps
def test_a_short_training_run_on_imported_demos(imported_for_training, tmp_path):
    from vrlpap_jax.config import load_config
    from vrlpap_jax.training import train

    _, demos = imported_for_training
    config = load_config("tiny", ["train.vis_steps=4", "train.cost_steps=2", "train.steps_per_call=2",
                                  "train.batch_size=16", "train.warmup_steps=1"])
    result = train(config, demos, tmp_path / "run")
    assert result.step == 6
    losses = [m["loss"] for m in result.metrics if "loss" in m]
    assert losses and np.all(np.isfinite(losses))
    assert {m["phase"] for m in result.metrics if "phase" in m} == {"vis", "cost"}


@pytest.mark.parametrize("msgtype", ["geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped",
                                     "nav_msgs/msg/Odometry"])
def test_pose_messages_of_every_supported_type(msgtype):
    from rosbags.typesys import Stores, get_typestore
    from scipy.spatial.transform import Rotation

    from vrlpap_jax.io.bags import pose_from_message

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    q = Rotation.from_euler("ZYX", [2.5, 0.1, -0.05]).as_quat()  # yaw 2.5 rad with some roll and pitch
    pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=1.5, y=-2.0, z=0.3),
                                       orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
    header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=12, nanosec=250_000_000),
                                      frame_id="map")
    with_cov = T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36))
    if msgtype == "geometry_msgs/msg/PoseStamped":
        msg = T[msgtype](header=header, pose=pose)
    elif msgtype == "geometry_msgs/msg/PoseWithCovarianceStamped":
        msg = T[msgtype](header=header, pose=with_cov)
    else:
        twist = T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=0, y=0, z=0),
                                               angular=T["geometry_msgs/msg/Vector3"](x=0, y=0, z=0)),
            covariance=np.zeros(36))
        msg = T[msgtype](header=header, child_frame_id="base_link", pose=with_cov, twist=twist)
    # Round trip through CDR, as it would come out of a bag.
    msg = ts.deserialize_cdr(ts.serialize_cdr(msg, msgtype), msgtype)
    stamp, x, y, yaw = pose_from_message(msg, msgtype)
    assert (stamp, x, y) == (12.25, 1.5, -2.0)
    assert yaw == pytest.approx(Rotation.from_quat(q).as_euler("ZYX")[0], abs=1e-12)
