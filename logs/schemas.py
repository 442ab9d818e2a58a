"""The ROS 2 message types and topic names of the log contract (``logs/__init__``), and the message
definitions (``ros2msg`` text) carried in every file we write. The CDR codec for these types is
``logs.cdr``.

``geometry_msgs/Quaternion`` is stored x, y, z, w. The ROS field names and the ROS order are spoken here
and in ``logs.cdr``; the conversion to our scalar-first ``_wxyz`` arrays happens in ``reader`` / ``writer``.
"""
from __future__ import annotations

# ---------------------------------------------------------------------------------------------
# Schema names
IMU = "sensor_msgs/msg/Imu"
MAGNETIC_FIELD = "sensor_msgs/msg/MagneticField"
NAV_SAT_FIX = "sensor_msgs/msg/NavSatFix"
QUATERNION_STAMPED = "geometry_msgs/msg/QuaternionStamped"
VECTOR3_STAMPED = "geometry_msgs/msg/Vector3Stamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
# Ours (ros2msg definitions below, carried in every file and on the live stream, so Foxglove and
# mcap_ros2 decode them like any ROS 2 type): the diagnostics the Foxglove layout plots.
MAG_RESIDUAL = "satfusion_msgs/msg/MagResidual"
ATTITUDE_ERROR = "satfusion_msgs/msg/AttitudeError"

SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
PROFILE = "ros2"

# Topics of the log contract
TOPIC_IMU = "/imu"
TOPIC_MAG = "/mag"
TOPIC_GNSS = "/gnss"
TOPIC_TRUTH_ATTITUDE = "/truth/attitude"
TOPIC_TRUTH_RATE = "/truth/angular_velocity"
TOPIC_TRUTH_BIAS = "/truth/gyro_bias"
TOPIC_TRUTH_FIELD = "/truth/magnetic_field_ref"
TOPIC_FUSED_IMU = "/fusion/imu"
TOPIC_FUSED_BIAS = "/fusion/gyro_bias"
TOPIC_FUSED_BIAS_SIGMA = "/fusion/gyro_bias_sigma"
TOPIC_FUSED_ATT_SIGMA = "/fusion/attitude_sigma_ref"     # Vector3Stamped: 1-sigma (rad) about the reference axes
TOPIC_FUSED_MAG_RESIDUAL = "/fusion/mag_residual"        # MagResidual at magnetometer epochs
TOPIC_FUSED_ATT_ERROR = "/fusion/attitude_error"          # AttitudeError against truth (logs with truth)
TOPIC_TF = "/tf"
# Another estimator's output carried beside the sensors (read into Measurements.reference): the
# onboard EKF2 of a PX4 log, written by `fusion import px4`; an Android phone's own gyro-bias estimate,
# written by `fusion import android`. Prefix -> name shown in reports.
REFERENCE_SOURCES = {"/px4/": "PX4 EKF2 (onboard)", "/android/": "Android OS (onboard)"}
REFERENCE_ATTITUDE = "attitude"          # geometry_msgs/QuaternionStamped, body -> frame_id
REFERENCE_GYRO_BIAS = "gyro_bias"        # geometry_msgs/Vector3Stamped, body frame, rad/s
BODY_FRAME_ID = "body"
TRUTH_BODY_FRAME_ID = "body_truth"      # /tf child frame of the truth (reference -> body_truth)

# ---------------------------------------------------------------------------------------------
# Message definitions (ros2msg), each the top-level text followed by every dependency, separated
# the way rosbag2 and mcap_ros2 write them.
_SEP = "=" * 80 + "\n"

_TIME = "int32 sec\nuint32 nanosec\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_VECTOR3 = "float64 x\nfloat64 y\nfloat64 z\n"
_QUATERNION = "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"
_NAV_SAT_STATUS = (
    "int8 STATUS_NO_FIX=-1\n"
    "int8 STATUS_FIX=0\n"
    "int8 STATUS_SBAS_FIX=1\n"
    "int8 STATUS_GBAS_FIX=2\n"
    "int8 status\n"
    "uint16 SERVICE_GPS=1\n"
    "uint16 SERVICE_GLONASS=2\n"
    "uint16 SERVICE_COMPASS=4\n"
    "uint16 SERVICE_GALILEO=8\n"
    "uint16 service\n"
)
_TRANSFORM = "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n"
_TRANSFORM_STAMPED = "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform\n"

_DEPENDENCY_TEXT = {
    "std_msgs/Header": _HEADER,
    "builtin_interfaces/Time": _TIME,
    "geometry_msgs/Vector3": _VECTOR3,
    "geometry_msgs/Quaternion": _QUATERNION,
    "sensor_msgs/NavSatStatus": _NAV_SAT_STATUS,
    "geometry_msgs/Transform": _TRANSFORM,
    "geometry_msgs/TransformStamped": _TRANSFORM_STAMPED,
}


def _msgdef(top: str, dependencies: tuple[str, ...]) -> str:
    parts = [top]
    for name in dependencies:
        parts.append(_SEP + f"MSG: {name}\n" + _DEPENDENCY_TEXT[name])
    return "".join(parts)


MSGDEF_TEXT: dict[str, str] = {
    IMU: _msgdef(
        "std_msgs/Header header\n"
        "geometry_msgs/Quaternion orientation\n"
        "float64[9] orientation_covariance\n"
        "geometry_msgs/Vector3 angular_velocity\n"
        "float64[9] angular_velocity_covariance\n"
        "geometry_msgs/Vector3 linear_acceleration\n"
        "float64[9] linear_acceleration_covariance\n",
        ("std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Quaternion", "geometry_msgs/Vector3"),
    ),
    MAGNETIC_FIELD: _msgdef(
        "std_msgs/Header header\n"
        "geometry_msgs/Vector3 magnetic_field\n"
        "float64[9] magnetic_field_covariance\n",
        ("std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Vector3"),
    ),
    NAV_SAT_FIX: _msgdef(
        "uint8 COVARIANCE_TYPE_UNKNOWN=0\n"
        "uint8 COVARIANCE_TYPE_APPROXIMATED=1\n"
        "uint8 COVARIANCE_TYPE_DIAGONAL_KNOWN=2\n"
        "uint8 COVARIANCE_TYPE_KNOWN=3\n"
        "std_msgs/Header header\n"
        "sensor_msgs/NavSatStatus status\n"
        "float64 latitude\n"
        "float64 longitude\n"
        "float64 altitude\n"
        "float64[9] position_covariance\n"
        "uint8 position_covariance_type\n",
        ("std_msgs/Header", "builtin_interfaces/Time", "sensor_msgs/NavSatStatus"),
    ),
    QUATERNION_STAMPED: _msgdef(
        "std_msgs/Header header\ngeometry_msgs/Quaternion quaternion\n",
        ("std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Quaternion"),
    ),
    VECTOR3_STAMPED: _msgdef(
        "std_msgs/Header header\ngeometry_msgs/Vector3 vector\n",
        ("std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Vector3"),
    ),
    TF_MESSAGE: _msgdef(
        "geometry_msgs/TransformStamped[] transforms\n",
        ("geometry_msgs/TransformStamped", "std_msgs/Header", "builtin_interfaces/Time",
         "geometry_msgs/Transform", "geometry_msgs/Vector3", "geometry_msgs/Quaternion"),
    ),
    MAG_RESIDUAL: _msgdef(
        "# The magnetometer against the field model at one magnetometer epoch (header.frame_id: body)\n"
        "std_msgs/Header header\n"
        "geometry_msgs/Vector3 residual_tesla   # measured - predicted (R_ref_body^T b_ref), body axes, T\n"
        "float64 norm_tesla                     # |residual_tesla|, T\n"
        "float64 normalized                     # norm_tesla / the magnetometer sigma (about sqrt(3) if the model holds)\n",
        ("std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Vector3"),
    ),
    ATTITUDE_ERROR: _msgdef(
        "# The estimate against truth (header.frame_id: the reference frame)\n"
        "std_msgs/Header header\n"
        "geometry_msgs/Vector3 rotation_vector_rad   # Log(R_ref_body_est R_ref_body_true^T), reference axes, rad\n"
        "float64 angle_rad                           # |rotation_vector_rad|: the geodesic angle, rad\n"
        "float64 angle_deg                           # the same in degrees (for a Plot panel)\n",
        ("std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Vector3"),
    ),
}


def canonical_schema_name(name: str) -> str:
    """``sensor_msgs/Imu`` (ROS 1 spelling, some converters) -> ``sensor_msgs/msg/Imu``."""
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name

