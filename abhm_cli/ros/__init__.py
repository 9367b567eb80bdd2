"""ROS inputs and outputs: ROS 1 bags, rosbag2 directories (sqlite3 or MCAP), bare .db3 and MCAP files.

The contract is formats/ros.md. In short: one or several scan topics (LaserScan or PointCloud2) are
streamed in stamp order across all the logs given; each scan gets its laser's pose in the fixed
frame at its stamp from tf, an odometry topic, a pose topic (read first, in a separate pass: pose
data is small) or an external TUM trajectory; scans whose pose cannot be looked up, or outside the
time window, are skipped and counted, never guessed.

Modules, in the order they build on each other (the settings are ``config.RosSettings``):

    errors       what damage looks like, in one place
    messages     message types, typestores, digests and the records decoders produce
    decoders     byte-level decoders of the standard messages, guarded by their digests
    log          RosLog: what every container gives (topics, time span, message stream)
    bag, rosbag2, mcap_file   one module per container (ours for ROS 1 bags, rosbags, the mcap
                 library); compression: their chunks; open: which container a path is
    tf           a tf2-style transform buffer
    stats        RosStats: what a read did, and why scans were skipped
    plan         scan topic, pose source and fixed frame; the pose pass
    projection, scans         scan assembly: a Scan per message, with its pose
    inspect      the report of ``abhm inspect``
    write        writing scans as ROS logs (the simulator, tests, benchmarks)
"""

from abhm_cli.config import RosSettings
from abhm_cli.ros.inspect import format_inspect, inspect_logs
from abhm_cli.ros.log import RosLog, TopicInfo
from abhm_cli.ros.messages import (
    LASERSCAN,
    ODOM_TYPES,
    POINTCLOUD2,
    POSE_TYPES,
    SCAN_TYPES,
    STANDARD_DIGESTS,
    TF_TYPES,
    CloudRecord,
    LaserRecord,
    PoseSample,
    RawMessage,
    ScanRecord,
    typestore,
)
from abhm_cli.ros.open import is_ros_log, open_ros_log, open_ros_logs
from abhm_cli.ros.plan import (RosPlan, ScanSource, choose_scan_topics, plan_ros_read, read_tf, read_transforms,
                               topics_of)
from abhm_cli.ros.scans import decoded_scans, read_ros_scans
from abhm_cli.ros.stats import RosStats, Skip
from abhm_cli.ros.tf import (TransformBuffer, normalize_frame, pose_topic_buffer, quat_from_yaw, trajectory_buffer,
                             yaw_of)
from abhm_cli.ros.write import CONTAINERS, MESSAGES, write_ros_log

__all__ = [
    "CONTAINERS",
    "LASERSCAN",
    "MESSAGES",
    "ODOM_TYPES",
    "POINTCLOUD2",
    "POSE_TYPES",
    "SCAN_TYPES",
    "STANDARD_DIGESTS",
    "TF_TYPES",
    "CloudRecord",
    "LaserRecord",
    "PoseSample",
    "RawMessage",
    "RosLog",
    "RosSettings",
    "RosPlan",
    "RosStats",
    "ScanRecord",
    "ScanSource",
    "Skip",
    "TopicInfo",
    "TransformBuffer",
    "choose_scan_topics",
    "decoded_scans",
    "format_inspect",
    "inspect_logs",
    "is_ros_log",
    "normalize_frame",
    "open_ros_log",
    "open_ros_logs",
    "plan_ros_read",
    "pose_topic_buffer",
    "quat_from_yaw",
    "read_ros_scans",
    "read_tf",
    "read_transforms",
    "topics_of",
    "trajectory_buffer",
    "typestore",
    "write_ros_log",
    "yaw_of",
]
