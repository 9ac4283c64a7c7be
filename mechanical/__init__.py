"""mechanical: the physical rig and its twin (gimbal eye, trocars, instruments, maneuvers, the virtual cameras), its
description (``rig.toml``), rigid transforms, the project's error base and range-checked settings.

The public API, by name (``from mechanical import Rig, load_rig``); each name is imported from its module on
first use (PEP 562), so that ``import mechanical`` stays light (no scipy, no mrcal until a name needs them).
"""

from __future__ import annotations

from mechanical.lazy import lazy_exports

# name -> the module that defines it
_EXPORTS = {
    "OcusimError": "mechanical.errors", "MechanicalError": "mechanical.errors",
    "SettingsError": "mechanical.settings", "Range": "mechanical.settings", "setting": "mechanical.settings",
    "range_of": "mechanical.settings", "check_value": "mechanical.settings", "load": "mechanical.settings",
    "check": "mechanical.settings",
    "LED_NAMES": "mechanical.rig", "EQUATOR_LEDS": "mechanical.rig", "TROCARS": "mechanical.rig",
    "INSTRUMENT_KINDS": "mechanical.rig", "SUPPORTED_LENSMODELS": "mechanical.rig",
    "ON_SPHERE_TOLERANCE_MM": "mechanical.rig", "RigError": "mechanical.rig", "GimbalSpec": "mechanical.rig",
    "InstrumentSpec": "mechanical.rig", "CameraSpec": "mechanical.rig", "Rig": "mechanical.rig",
    "default_rig_path": "mechanical.rig", "default_rig": "mechanical.rig", "load_rig": "mechanical.rig",
    "parse_rig": "mechanical.rig", "load_camera_model": "mechanical.rig",
    "gimbal_rotation": "mechanical.transforms", "quat_from_matrix": "mechanical.transforms",
    "matrix_from_quat": "mechanical.transforms", "make_T": "mechanical.transforms",
    "T_about": "mechanical.transforms", "apply_T": "mechanical.transforms", "T_from_rt": "mechanical.transforms",
    "rt_from_T": "mechanical.transforms", "invert_T": "mechanical.transforms",
    "look_at_rt_cam_rig": "mechanical.transforms",
    "GimbalError": "mechanical.gimbal", "GimbalState": "mechanical.gimbal", "GimbalEye": "mechanical.gimbal",
    "PoseError": "mechanical.instruments", "InstrumentPose": "mechanical.instruments",
    "pivot_pose": "mechanical.instruments",
    "ManeuverError": "mechanical.maneuvers", "Keyframe": "mechanical.maneuvers",
    "ManeuverSample": "mechanical.maneuvers", "Tremor": "mechanical.maneuvers", "Maneuver": "mechanical.maneuvers",
    "retina_point": "mechanical.maneuvers", "load_maneuver": "mechanical.maneuvers",
    "led_normal": "mechanical.occlusion", "occlusion_reason": "mechanical.occlusion",
    "RigState": "mechanical.twin", "rig_state": "mechanical.twin", "VirtualRig": "mechanical.twin",
    "SensorSpec": "mechanical.virtual_cameras", "load_sensor": "mechanical.virtual_cameras",
    "CameraFrame": "mechanical.virtual_cameras", "VirtualCameras": "mechanical.virtual_cameras",
    "read_text_file": "mechanical.textfile",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
