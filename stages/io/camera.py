"""Camera intrinsics as a stage: K (OpenCV pinhole, px, integer pixel centres) and the frames
the rest of the pipeline sees (undistorted when the calibration has distortion).

Implementations: `fov` (K from a horizontal field of view), `file` (YAML/JSON), `opencv-dat`
(the handpose3d calibration format) and `scene` (the demo's true K). A calibration made at
another resolution than the decoded frames (e.g. `decode.max_side`) is rescaled to them.
"""

from __future__ import annotations

from pydantic import Field

from dag import StageConfig, stage, unchanged

CAMERA = {"frames": "u8[T,H,W,3] sRGB, undistorted",
          "K": "f64[3,3] px"}


def _fit_to_frames(K, calib_size, decode):
    """K for the decoded frames: rescaled when the calibration size differs (resize), kept when
    the decoder only cropped an odd pixel at the right/bottom."""
    import numpy as np

    from stages.common.camera import scale_intrinsics

    _, H, W, _ = decode["frames"].shape
    size = calib_size or decode.attrs.get("src_size") or [W, H]
    sw, sh = int(size[0]), int(size[1])
    if abs(sw - W) <= 1 and abs(sh - H) <= 1:
        return np.asarray(K, dtype=np.float64)
    return scale_intrinsics(K, (sw, sh), (W, H))


class FovCfg(StageConfig):
    fov_deg: float = Field(60.0, gt=1, lt=170, description="horizontal field of view, degrees")


@stage("camera", impl="fov", config=FovCfg, outputs=CAMERA, kind="per_frame", window=0,
       inputs={"decode": "decode"}, dims_from="decode",
       default=True, version=1)
def camera_fov(decode, *, cfg: FovCfg, t: slice) -> dict:
    """K from a horizontal field of view (principal point at the image centre, no distortion)."""
    from stages.common.camera import k_from_fov

    fr = decode["frames"]            # the frames are decode's: stored as links, not a copy
    return {"frames": unchanged(decode), "K": k_from_fov(fr.shape[2], fr.shape[1], cfg.fov_deg)}


class FileCfg(StageConfig):
    path: str = Field(..., description="calibration file")
    size: list[int] | None = Field(None, min_length=2, max_length=2,
                                   description="[w, h] the calibration was made at "
                                               "(default: the file's, else the video's own size)")
    undistort: bool = Field(True, description="undistort the frames when distortion is given")


def _calibrated(cfg: FileCfg, decode, t: slice, reader) -> dict:
    import numpy as np

    from stages.io._calibration import undistorter

    cal = reader(cfg.path)
    K = _fit_to_frames(cal["K"], cfg.size or cal.get("size"), decode)
    dist = cal.get("dist")
    if cfg.undistort and dist is not None and np.any(np.asarray(dist) != 0):
        _, H, W, _ = decode["frames"].shape
        fix = undistorter(K, dist, (W, H))
        return {"frames": np.stack([fix(f) for f in decode["frames"][t]]), "K": K}
    return {"frames": unchanged(decode), "K": K}    # stored as links to decode's chunks


@stage("camera", impl="file", config=FileCfg, outputs=CAMERA, kind="per_frame", window=0,
       inputs={"decode": "decode"}, dims_from="decode",
       external=lambda c: {"path": c.path}, version=1)
def camera_file(decode, *, cfg: FileCfg, t: slice) -> dict:
    """K and distortion from a YAML/JSON file (fx, fy, cx, cy or K; dist)."""
    from stages.io._calibration import read_camera_file

    return _calibrated(cfg, decode, t, read_camera_file)


@stage("camera", impl="opencv-dat", config=FileCfg, outputs=CAMERA, kind="per_frame",
       window=0,
       inputs={"decode": "decode"}, dims_from="decode",
       external=lambda c: {"path": c.path}, version=1)
def camera_dat(decode, *, cfg: FileCfg, t: slice) -> dict:
    """K and distortion from an OpenCV text calibration (`intrinsic:` / `distortion:` blocks)."""
    from stages.io._calibration import read_opencv_dat

    return _calibrated(cfg, decode, t, read_opencv_dat)


class SceneCamCfg(StageConfig):
    pass


@stage("camera", impl="scene", config=SceneCamCfg, outputs=CAMERA, kind="per_frame", window=0,
       inputs={"decode": "decode", "scene": "scene"},
       dims_from="decode", version=1)
def camera_scene(decode, scene, *, cfg: SceneCamCfg, t: slice) -> dict:
    """The demo scene's true K."""
    import numpy as np

    return {"frames": unchanged(decode), "K": np.asarray(scene["K"][:], dtype=np.float64)}
