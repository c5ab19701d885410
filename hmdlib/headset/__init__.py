"""From a real headset to hmdlib's input: device conventions, tracker offsets, calibration, resampling to
30 Hz on SE(3), the recorded log format, replay through a model and export (BVH, npz).

    from hmdlib.headset import read_headset_log, headset_input, stream_bodies, write_bvh
    log = read_headset_log("examples/headset_unity_90hz.csv")      # Unity convention, 90 Hz
    frames = headset_input(log)                                     # SMPL frame, 30 Hz, calibrated
    bodies = stream_bodies(model, frames)                           # [M, 22, 4, 4]
    write_bvh("body.bvh", bodies, frames.fps)

Modules: ``conventions`` (OpenXR, Unity, hmdlib; the change of basis), ``offsets`` (grip/eye -> joints),
``resample`` (timestamped streams -> 30 Hz), ``calibration`` (floor, yaw, lost trackers), ``log`` (the CSV /
JSON-lines format), ``pipeline`` (log -> model input -> bodies), ``live`` (the same, sample by sample, for a
live device), ``export`` (BVH, npz), ``device_log`` (logs made from motion, as a device would record them). docs/headset.md has the conventions and the format.
"""

from hmdlib.headset.calibration import (
    CALIBRATION_SECONDS,
    MAX_HEAD_GAP,
    Calibration,
    estimate_calibration,
    hold_last_valid,
)
from hmdlib.headset.conventions import (
    CONVENTIONS,
    QUATERNION_TOLERANCE,
    DeviceConvention,
    device_to_smpl,
    get_convention,
    pose_from_position_quaternion,
    pose_to_position_quaternion,
    smpl_to_device,
)
from hmdlib.headset.device_log import device_log_from_motion, synthetic_device_log
from hmdlib.headset.errors import HeadsetInputError
from hmdlib.headset.export import (
    bvh_round_trip_error,
    read_bvh_joints,
    write_bvh,
    write_stream_npz,
)
from hmdlib.headset.live import LiveFrame, LiveHeadset
from hmdlib.headset.log import CSV_COLUMNS, HeadsetLog, read_headset_log, write_headset_log
from hmdlib.headset.offsets import DEFAULT_OFFSETS, TRACKERS, TrackerOffsets
from hmdlib.headset.pipeline import (
    HeadsetInput,
    headset_input,
    joints_from_device,
    log_to_stream,
    stream_bodies,
)
from hmdlib.headset.resample import MAX_GAP, TrackedStream, interpolate_stream, make_stream, resample_stream

__all__ = [
    "CALIBRATION_SECONDS",
    "MAX_HEAD_GAP",
    "MAX_GAP",
    "QUATERNION_TOLERANCE",
    "CONVENTIONS",
    "CSV_COLUMNS",
    "DEFAULT_OFFSETS",
    "TRACKERS",
    "Calibration",
    "DeviceConvention",
    "HeadsetInput",
    "HeadsetInputError",
    "HeadsetLog",
    "LiveFrame",
    "LiveHeadset",
    "TrackedStream",
    "TrackerOffsets",
    "bvh_round_trip_error",
    "device_log_from_motion",
    "device_to_smpl",
    "estimate_calibration",
    "get_convention",
    "headset_input",
    "hold_last_valid",
    "interpolate_stream",
    "joints_from_device",
    "log_to_stream",
    "make_stream",
    "pose_from_position_quaternion",
    "pose_to_position_quaternion",
    "read_bvh_joints",
    "read_headset_log",
    "resample_stream",
    "smpl_to_device",
    "stream_bodies",
    "synthetic_device_log",
    "write_bvh",
    "write_headset_log",
    "write_stream_npz",
]
