"""The built-in rig, and the script that writes it into ``mechanical/data/``.

Run ``python -m mechanical.default_rig`` after changing a number here; a test checks that the shipped files match.

Geometry: eye radius 12 mm centred at the rig origin; two equator LEDs 90 degrees apart on the patient's-feet side,
pointing 60 degrees below the horizontal towards the cameras; pars-plana trocars 49 degrees from the visual axis
(about 4 mm behind the limbus) at 10 and 2 o'clock; three cameras 110 mm from the eye centre, 35 degrees off the
downward vertical, 120 degrees apart in azimuth, 1280x1024 with a focal length that makes the 30 mm working volume
about 900 pixels tall.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from mechanical.rig import CameraSpec, GimbalSpec, InstrumentSpec, Rig
from mechanical.transforms import look_at_rt_cam_rig

EYE_RADIUS_MM = 12.0
CAMERA_DISTANCE_MM = 110.0
CAMERA_POLAR_DEG = 35.0
CAMERA_AZIMUTHS_DEG = (90.0, 210.0, 330.0)
IMAGER_SIZE = (1280, 1024)
# Per-camera intrinsics of LENSMODEL_OPENCV8 (fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6): each lens a little
# different, as real ones are, with barrel distortion of about 5 px at the image corners.
INTRINSICS = (
    (3310.0, 3306.0, 641.3, 509.8, -0.21, 0.35, 2.0e-4, -3.0e-4, -0.40, 0.0, 0.0, 0.0),
    (3296.0, 3293.5, 637.9, 514.2, -0.19, 0.28, -1.5e-4, 2.5e-4, -0.31, 0.0, 0.0, 0.0),
    (3321.0, 3318.0, 642.6, 511.1, -0.23, 0.41, 1.0e-4, 1.0e-4, -0.47, 0.0, 0.0, 0.0),
)


def _on_sphere(polar_deg: float, azimuth_deg: float, radius: float) -> np.ndarray:
    th, ph = np.radians(polar_deg), np.radians(azimuth_deg)
    return radius * np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])


def build_default_rig() -> Rig:
    """Construct the built-in rig in code (the shipped files are this, written out)."""
    import mrcal

    cameras = []
    for i, (az, intr) in enumerate(zip(CAMERA_AZIMUTHS_DEG, INTRINSICS, strict=True)):
        position = CAMERA_DISTANCE_MM * np.array([
            np.sin(np.radians(CAMERA_POLAR_DEG)) * np.cos(np.radians(az)),
            np.sin(np.radians(CAMERA_POLAR_DEG)) * np.sin(np.radians(az)),
            -np.cos(np.radians(CAMERA_POLAR_DEG)),
        ])
        rt_cam_rig = look_at_rt_cam_rig(position, np.zeros(3), up_hint=np.array([0.0, 1.0, 0.0]))
        model = mrcal.cameramodel(intrinsics=("LENSMODEL_OPENCV8", np.array(intr)), imagersize=IMAGER_SIZE,
                                  rt_cam_ref=rt_cam_rig)
        cameras.append(CameraSpec(name=f"cam{i}", model_path=f"cameras/{i}.cameramodel", model=model))
    k = np.array([30.0, 30.0, 20.0])
    inertia = np.array([3.0, 3.0, 2.5])
    damping_ratio = 0.8
    return Rig(
        eye_radius_mm=EYE_RADIUS_MM,
        eye_center_mm=np.zeros(3),
        gimbal=GimbalSpec(stiffness_nmm_per_rad=k,
                          damping_nmms_per_rad=np.round(2 * damping_ratio * np.sqrt(k * inertia / 1000.0), 4),
                          inertia_kgmm2=inertia, limits_rad=np.array([0.35, 0.35, 0.5])),
        leds={"eye_a": np.round(_on_sphere(90.0, -45.0, EYE_RADIUS_MM), 6),
              "eye_b": np.round(_on_sphere(90.0, -135.0, EYE_RADIUS_MM), 6)},
        led_emission_half_angle_rad=round(np.radians(75.0), 6),
        led_tilt_rad=round(np.radians(60.0), 6),
        trocars={"light": np.round(_on_sphere(49.0, 150.0, EYE_RADIUS_MM), 6),
                 "tool": np.round(_on_sphere(49.0, 30.0, EYE_RADIUS_MM), 6)},
        instruments={
            "light_pipe": InstrumentSpec("light_pipe", "light_pipe", length_mm=32.0, radius_mm=0.32),
            "vitrector": InstrumentSpec("vitrector", "vitrector", length_mm=32.0, radius_mm=0.32, port_offset_mm=0.3),
            "forceps": InstrumentSpec("forceps", "forceps", length_mm=32.0, radius_mm=0.32, jaw_length_mm=1.2),
            "endolaser": InstrumentSpec("endolaser", "endolaser", length_mm=32.0, radius_mm=0.32),
        },
        mount={"light": "light_pipe", "tool": "forceps"},
        cameras=cameras,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description="Write the built-in rig (rig.toml and camera models).")
    parser.add_argument("directory", nargs="?", type=Path, default=Path(__file__).parent / "data")
    args = parser.parse_args()
    print(build_default_rig().save(args.directory))


if __name__ == "__main__":
    main()
