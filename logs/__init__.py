"""File formats: the only package that imports ``mcap`` (DESIGN: logs/ knows nothing about estimation).

The log contract (ROS 2 messages in MCAP; schema encoding ``ros2msg``, message encoding ``cdr``):

Input topics (``read_log``; found by these names, else by schema, else by ``imu_topic=`` etc.)
  ``/imu``   sensor_msgs/msg/Imu: ``angular_velocity`` rad/s, body frame, ``header.stamp`` UTC;
             ``linear_acceleration`` m/s^2 kept unless ``linear_acceleration_covariance[0] == -1``
             (or all zero); ``orientation_covariance[0] == -1`` means no orientation.
  ``/mag``   sensor_msgs/msg/MagneticField: tesla, body frame; NaN components = not measured.
  ``/gnss``  sensor_msgs/msg/NavSatFix: lat/lon deg, alt m (WGS-84) -> ``GnssTrack`` (optional).
  Metadata records: ``site`` (lat_deg, lon_deg, alt_m), ``orbit`` (tle_line1, tle_line2),
  ``sensor_profile`` (gyro, mag, free strings), ``scenario`` (free, -> ``notes['scenario']``).
  Truth (simulated logs): ``/truth/attitude`` geometry_msgs/msg/QuaternionStamped (body ->
  reference, ``header.frame_id`` = 'eci' | 'ned' | 'enu'), ``/truth/angular_velocity`` and
  ``/truth/gyro_bias`` Vector3Stamped (rad/s, body), ``/truth/magnetic_field_ref`` Vector3Stamped
  (tesla, reference frame).

Output topics (``write_fused``; ``read_fused`` reads them back)
  ``/fusion/imu`` sensor_msgs/msg/Imu, ``header.frame_id`` = reference frame: ``orientation`` =
  q_ref_body, ``orientation_covariance`` = Estimate.cov_att_rad2 (3x3 row-major, rad^2, about the
  reference axes), ``angular_velocity`` = bias-corrected rate (zeros when the estimate has none),
  ``angular_velocity_covariance[0] = linear_acceleration_covariance[0] = -1``.
  ``/fusion/gyro_bias``, ``/fusion/gyro_bias_sigma`` geometry_msgs/msg/Vector3Stamped, rad/s, body.
  ``/fusion/attitude_sigma_ref`` Vector3Stamped: 1 sigma, rad, about the reference axes.
  ``/tf`` tf2_msgs/msg/TFMessage: one transform reference frame -> ``body`` (rotation q_ref_body,
  zero translation) for Foxglove's 3D panel; with truth also reference -> ``body_truth``.
  From ``fusion.types.FusedExtras``: ``/fusion/mag_residual`` satfusion_msgs/msg/MagResidual
  (``residual_tesla`` body axes, ``norm_tesla``, ``normalized``) at magnetometer epochs;
  ``/fusion/attitude_error`` satfusion_msgs/msg/AttitudeError (``rotation_vector_rad`` about the
  reference axes, ``angle_rad``, ``angle_deg``); the definitions are in ``schemas.MSGDEF_TEXT`` and
  in every file. Metadata record ``fusion`` (estimator, frame, has_omega).

Everywhere: ``header.stamp`` = the sample time; MCAP log_time = publish_time = the stamp; ROS
quaternions are x, y, z, w, our arrays ``*_wxyz`` (converted in reader/writer only); times are int64
ns since the Unix epoch. Every failure is a ``fusion.errors.LogError`` (``LogUnitsError`` for a
wrong unit) with one line: the file, what was expected, what arrived.

Modules, one concept each. Reading: ``mcap_walk`` (the one pass over the file: framing, damage,
resource bounds) fills an ``mcap_scan.McapScan``; ``topics`` finds which topic is which sensor and
decodes it; ``checks`` orders the stamps and checks the values (saturation, the units gate);
``reader`` puts the log together (``read_log``, ``read_fused``), ``stream`` does the same part by part
(``LogStream``). The messages: ``schemas`` (ROS 2 types, topic names, definitions), ``cdr`` (the codec),
``payloads`` (message bytes in blocks). Writing: ``writer`` (our topics) on ``mcap_file`` (the MCAP
records, in bulk), atomically through ``fusion.atomic``. Also ``info`` (``fusion info``), the other
file formats ``noise_yaml`` (noise files) and ``calibration_json`` (magnetometer calibrations), and
``importers/`` (other recorders' formats -> the contract).
"""
from .info import format_info, log_info
from .reader import read_fused, read_log
from .writer import write_fused, write_log

__all__ = ["read_log", "read_fused", "write_log", "write_fused", "log_info", "format_info"]
