"""A small ROS 1 bag of a straight drive: CompressedImage frames and nav_msgs/Odometry at 20 Hz.

    python tests/fake_bag.py OUT.bag NUM_FRAMES [START_UNIX_S]
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

IMAGE_TOPIC, ODOM_TOPIC = "/camera/image/compressed", "/odom"


def write_drive_bag(path: Path, num_frames: int, start_unix_s: float = 1_700_000_000.0, size=(160, 90)) -> Path:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    t = store.types
    Image, Odom, Header, Time = (t[n] for n in ("sensor_msgs/msg/CompressedImage", "nav_msgs/msg/Odometry",
                                                "std_msgs/msg/Header", "builtin_interfaces/msg/Time"))
    geo = "geometry_msgs/msg/"
    Pose, PoseCov, Point, Quat, Twist, TwistCov, Vec = (t[geo + n] for n in (
        "Pose", "PoseWithCovariance", "Point", "Quaternion", "Twist", "TwistWithCovariance", "Vector3"))
    rng = np.random.default_rng(0)
    with Writer(Path(path)) as w:
        cam = w.add_connection(IMAGE_TOPIC, Image.__msgtype__, typestore=store)
        odom = w.add_connection(ODOM_TOPIC, Odom.__msgtype__, typestore=store)
        for i in range(num_frames):
            ns = int(round(start_unix_s * 1e9)) + i * 50_000_000
            stamp = Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
            position = Point(x=0.5 * i * 0.05, y=0.0, z=0.0)
            pose = PoseCov(pose=Pose(position=position, orientation=Quat(x=0.0, y=0.0, z=0.0, w=1.0)),
                           covariance=np.zeros(36))
            twist = TwistCov(twist=Twist(linear=Vec(x=0.5, y=0.0, z=0.0), angular=Vec(x=0.0, y=0.0, z=0.0)),
                             covariance=np.zeros(36))
            msg = Odom(header=Header(seq=i, stamp=stamp, frame_id="odom"), child_frame_id="base_link", pose=pose,
                       twist=twist)
            w.write(odom, ns, store.serialize_ros1(msg, Odom.__msgtype__))
            image = rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
            data = np.frombuffer(cv2.imencode(".png", image)[1].tobytes(), np.uint8)
            msg = Image(header=Header(seq=i, stamp=stamp, frame_id="camera"), format="png", data=data)
            w.write(cam, ns, store.serialize_ros1(msg, Image.__msgtype__))
    return Path(path)


if __name__ == "__main__":
    write_drive_bag(Path(sys.argv[1]), int(sys.argv[2]), *(float(a) for a in sys.argv[3:4]))
